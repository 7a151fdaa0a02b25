"""Image folders and single images, treated as frame sequences at a chosen frame rate."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, require_readable_file
from .frame_source import Frame, FrameSource

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
"""Lower-case suffixes read as images (matched case-insensitively)."""

DEFAULT_IMAGE_FPS = 30.0
"""Frame rate assumed for image inputs when the caller gives none."""


def is_image_path(path: Path) -> bool:
    """True when ``path`` has one of ``IMAGE_EXTENSIONS`` (whatever its case)."""
    return path.suffix.lower() in IMAGE_EXTENSIONS


def natural_sort_key(name: str) -> list[int | str]:
    """Key that orders ``frame2.png`` before ``frame10.png`` (digit runs compare as numbers)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """The image files directly inside ``folder``, in natural order.

    Hidden files are skipped: they are usually OS metadata (macOS ``._frame001.jpg``), not
    frames.
    """
    images = [
        entry
        for entry in folder.iterdir()
        if entry.is_file() and not entry.name.startswith(".") and is_image_path(entry)
    ]
    return sorted(images, key=lambda entry: natural_sort_key(entry.name))


def read_rgb_image(path: Path) -> np.ndarray:
    """Decode one image file to ``(H, W, 3)`` uint8 RGB, or raise ``InputError``.

    ``cv2.imread`` with ``IMREAD_COLOR`` applies the EXIF orientation of phone photos and
    converts grey, alpha and 16-bit images to 8-bit three-channel colour.
    """
    require_readable_file(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "cannot be decoded as an image (not an image or damaged)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class ImageSequenceSource(FrameSource):
    """Frames from a list of image files, frame ``i`` at ``i / fps`` seconds.

    All images must have the size of the first one; images are decoded only when iterated,
    so a later unreadable or differently sized image raises ``InputError`` at that frame.
    """

    def __init__(
        self,
        path: Path,
        name: str,
        image_paths: Sequence[Path],
        fps: float = DEFAULT_IMAGE_FPS,
    ) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        if not image_paths:
            raise InputError(
                path, f"contains no images (accepted extensions: {', '.join(IMAGE_EXTENSIONS)})"
            )
        first_image = read_rgb_image(image_paths[0])
        height, width = first_image.shape[:2]
        super().__init__(path, name, tuple(image_paths), len(image_paths), fps, (width, height))

    @classmethod
    def from_folder(cls, folder: str | Path, fps: float = DEFAULT_IMAGE_FPS) -> ImageSequenceSource:
        """All images directly inside ``folder``, in natural filename order."""
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(folder, "is not a folder")
        return cls(folder, folder.name, list_images(folder), fps)

    @classmethod
    def from_image(cls, image: str | Path, fps: float = DEFAULT_IMAGE_FPS) -> ImageSequenceSource:
        """One image as a one-frame source."""
        image = Path(image)
        return cls(image, image.stem, [image], fps)

    def _iter_frames(self, indices: range) -> Iterator[Frame]:
        self.ended_early = False
        for index in indices:
            image_path = self.files[index]
            image = read_rgb_image(image_path)
            if (image.shape[1], image.shape[0]) != self.size:
                raise InputError(
                    image_path,
                    f"is {image.shape[1]}x{image.shape[0]} but the sequence's first image "
                    f"{self.files[0].name} is {self.size[0]}x{self.size[1]}",
                )
            yield Frame(index, index / self.fps, image)
