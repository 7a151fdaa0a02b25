"""Errors and warnings raised by the input layer."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """An input path that cannot be used, with the path and the problem in the message.

    Raised instead of letting OpenCV fail later with a message (or a ``None``) that does not
    say which file was at fault.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem


class TruncatedStreamWarning(UserWarning):
    """A video stopped decoding before the frame count its container declares.

    The frames that did decode were yielded; the source's ``ended_early`` flag is set too.
    """


def require_readable_file(path: Path) -> None:
    """Raise ``InputError`` unless ``path`` is an existing, readable, non-empty file."""
    if not path.exists():
        raise InputError(path, "does not exist")
    if not path.is_file():
        raise InputError(path, "is not a regular file")
    try:
        with path.open("rb") as handle:
            is_empty = not handle.read(1)
    except OSError as error:
        raise InputError(path, f"cannot be read ({error.strerror})") from error
    if is_empty:
        raise InputError(path, "is an empty file (0 bytes)")
