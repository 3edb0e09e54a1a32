"""The root of every error this product raises on purpose, and the shape most of them share.

Each module keeps its own subclasses (``SettingsError``, ``CameraError``, ...), each building
its own message; catching ``JugglerError`` catches exactly the failures the product names, and
nothing else (a bug's ``TypeError`` still surfaces as a traceback).
"""

from os import PathLike


class JugglerError(Exception):
    """A failure the product detected and can name: bad input, a missing device, a refusal."""


class LocatedError(JugglerError):
    """A failure at a place a person can look at: ``where: problem``.

    ``where`` names the file, setting, device or element (``config file lab.toml``,
    ``camera_rig.exposure_s = 0.5``, ``<Rob>``), ``problem`` what is wrong there and, where it
    helps, what to do. A subclass with a finer place inside ``where`` (a line, an item) takes it
    as ``at`` and says in ``AT`` how it reads. The facts are attributes, for handlers, and the
    exception's arguments, so it pickles to a worker process as it was raised. A problem that
    is a list of lines starts with a newline.
    """

    AT = "{where}, {at}"

    def __init__(self, where: str | PathLike[str], problem: str, at: object = None) -> None:
        super().__init__(where, problem, *(() if at is None else (at,)))  # as the caller passed
        self.where, self.problem, self.at = str(where), problem, at

    def __str__(self) -> str:
        place = self.where if self.at is None else self.AT.format(where=self.where, at=self.at)
        sep = "" if self.problem.startswith("\n") else " "
        return f"{place}:{sep}{self.problem}"
