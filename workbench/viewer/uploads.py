"""Validation of files uploaded in the browser: type, size, mode — with a message, never a crash."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, UnidentifiedImageError


def read_upload(
    name: str, content: bytes, shape: tuple[int, int], mode: str
) -> tuple[np.ndarray | None, str | None]:
    """Decode an uploaded image; returns (array, None) or (None, message)."""
    try:
        with Image.open(io.BytesIO(content)) as im:
            im.load()
            arr = np.asarray(im.convert(mode))
    except (UnidentifiedImageError, OSError, ValueError):
        return None, f"`{name}` is not an image PIL can read (use PNG or JPEG)"
    if arr.shape[:2] != shape:
        return None, (f"`{name}` is {arr.shape[1]}×{arr.shape[0]}; the scene's camera is "
                      f"{shape[1]}×{shape[0]}")  # fmt: skip
    return arr, None
