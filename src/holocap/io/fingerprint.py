"""Content fingerprints that key caches of per-source results."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

from .dispatch import open_source

SAMPLE_BYTES = 1 << 20
"""Bytes hashed from each end of a file; smaller files are hashed whole."""

_FINGERPRINT_VERSION = b"holocap.io.source_fingerprint/1"


def _hash_file_sample(update: Callable[[bytes], object], path: Path) -> None:
    """Feed ``path``'s size and its first and last ``SAMPLE_BYTES`` bytes to ``update``."""
    size = path.stat().st_size
    update(size.to_bytes(8, "little"))
    with path.open("rb") as handle:
        if size <= 2 * SAMPLE_BYTES:
            update(handle.read())
        else:
            update(handle.read(SAMPLE_BYTES))
            handle.seek(size - SAMPLE_BYTES)
            update(handle.read(SAMPLE_BYTES))


def source_fingerprint(path: str | Path) -> str:
    """A hex SHA-256 of a source's content, stable across copies, renames and touches.

    It covers the frame count and, for every file behind the source (the video, or each
    image in frame order), the file size and its first and last ``SAMPLE_BYTES``. Names,
    folders and modification times are left out on purpose. Reading parameters (image fps,
    frame range, stride) are not part of it: include them in the cache key if they matter.
    """
    source = open_source(path)
    hasher = hashlib.sha256(_FINGERPRINT_VERSION)
    hasher.update(source.frame_count.to_bytes(8, "little"))
    for file in source.files:
        _hash_file_sample(hasher.update, file)
    return hasher.hexdigest()
