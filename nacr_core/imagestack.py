"""A stack of RGB images in one memory-mapped file: a stage that samples pixels from
thousands of images keeps none of them decoded in its own memory; the OS pages in what a
step reads and may drop it again."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np


class ImageStack(Sequence):
    """RGB uint8 images (H, W, 3), of one or several sizes, read-only. `pixels` is all their
    pixels as one (P, 3) array, image after image; `starts[i]` is image i's first pixel."""

    def __init__(self, pixels: np.ndarray, shapes: list[tuple[int, int]]):
        self.pixels = pixels
        self.shapes = shapes
        self.starts = np.concatenate([[0], np.cumsum([h * w for h, w in shapes])]).astype(np.int64)

    @classmethod
    def write(cls, images: Iterable[np.ndarray], folder: Path | None = None) -> ImageStack:
        """The images, taken one at a time, written to a file in `folder` (the system's
        temporary folder if None) and mapped from it. The file is unlinked as soon as it is
        mapped: it takes no room once the stack is gone, and a crash leaves nothing behind."""
        fd, name = tempfile.mkstemp(prefix=".images-", suffix=".u8", dir=folder)
        try:
            shapes = []
            with os.fdopen(fd, "wb") as f:
                for im in images:
                    if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
                        raise ValueError(f"an RGB uint8 (H, W, 3) image, not {im.dtype} {im.shape}")
                    f.write(np.ascontiguousarray(im).tobytes())
                    shapes.append(im.shape[:2])
            total = sum(h * w for h, w in shapes)
            pixels = (
                np.memmap(name, dtype=np.uint8, mode="r", shape=(total, 3))
                if total
                else np.zeros((0, 3), np.uint8)
            )
        finally:
            os.unlink(name)
        return cls(pixels, shapes)

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"image {i} of a stack of {len(self)}")
        i %= len(self)
        h, w = self.shapes[i]
        return self.pixels[self.starts[i] : self.starts[i + 1]].reshape(h, w, 3)
