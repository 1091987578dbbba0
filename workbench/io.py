"""Atomic file writes and image I/O: a crash or Ctrl-C never leaves a half-written result."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image


def _atomic(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    return _atomic(path, data)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return _atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj) -> Path:
    return _atomic(path, (json.dumps(obj, indent=2) + "\n").encode("utf-8"))


def image_bytes(array: np.ndarray, fmt: str = "PNG") -> bytes:
    """Encode an (H, W), (H, W, 3) or (H, W, 4) uint8 array."""
    import io as _io

    buf = _io.BytesIO()
    im = array if isinstance(array, Image.Image) else Image.fromarray(np.ascontiguousarray(array))
    im.save(buf, format=fmt)
    return buf.getvalue()


def write_image_atomic(path: str | os.PathLike, array: np.ndarray) -> Path:
    return _atomic(path, image_bytes(array, "PNG"))


def read_image(path: str | os.PathLike, *, mode: str | None = None) -> np.ndarray:
    """Read an image as uint8 (``mode`` as in PIL: "L", "RGB", "RGBA"); errors name the file."""
    from .psml.errors import PSMLError

    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            if mode is not None and im.mode != mode:
                im = im.convert(mode)
            return np.asarray(im).copy()
    except FileNotFoundError:
        raise PSMLError("image not found", file=str(path)) from None
    except Exception as e:  # PIL raises many kinds for broken files
        raise PSMLError(f"cannot read image: {e}", file=str(path)) from None
