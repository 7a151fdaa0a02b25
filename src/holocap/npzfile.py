"""Versioned ``.npz`` files: atomic writes and checked reads, shared by every data object."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from holocap.atomic import write_atomic


def write_npz_atomic(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` to ``path`` so that a reader never sees a half-written file."""
    def write(temporary: str) -> None:
        with open(temporary, "wb") as stream:
            np.savez(stream, **arrays)

    return write_atomic(path, write)


def read_npz(path: Path, file_format: str, version: int, error: type[ValueError]) -> dict[str, np.ndarray]:
    """Read a holocap ``.npz`` file, checking its format tag and version."""
    if not path.exists():
        raise error(f"{path}: file does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as exc:  # numpy raises several types for a corrupt archive
        raise error(f"{path}: not a readable .npz file ({exc})") from exc
    found_format = str(arrays.get("format", ""))
    if found_format != file_format:
        raise error(f"{path}: field 'format' is {found_format!r}, expected {file_format!r}")
    found_version = int(arrays.get("version", -1))
    if found_version != version:
        raise error(f"{path}: field 'version' is {found_version}, this holocap reads version {version}")
    return arrays
