"""Pure algorithms: flight physics, frames, prediction, vision geometry, kinematics, control.

No sockets, threads, files or clocks in here; everything runs the same live and in batch.
Each name is imported from its module (``core.physics``, ``core.frames``, ``core.throws``,
``core.settings``, ``core.errors``, the subpackages); this package itself imports nothing, so
``core.errors`` costs the RSI responder process no numba, pydantic or scipy.
"""
