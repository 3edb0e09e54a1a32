"""The root of every error this product raises on purpose.

Each module keeps its own subclasses (``SettingsError``, ``CameraError``, ...), each building
its own message; catching ``JugglerError`` catches exactly the failures the product names, and
nothing else (a bug's ``TypeError`` still surfaces as a traceback).
"""


class JugglerError(Exception):
    """A failure the product detected and can name: bad input, a missing device, a refusal."""
