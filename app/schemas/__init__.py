"""Foxglove's official JSON schemas as package data (see README.md here), read with
``importlib.resources.files("app.schemas")`` by ``app.recording.channels``."""
