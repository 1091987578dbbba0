"""Files in and out. Reads are size-limited and every problem names the file; writes are atomic
per file (a crash never leaves half a PNG), and a command's outputs go out as one set
(:func:`result_set`), so a folder never mixes files from two runs.
"""

from __future__ import annotations

import contextlib
import io as _io
import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

MAX_TEXT_BYTES = 1 << 20  # a grammar, properties or scene file
MAX_IMAGE_BYTES = 64 << 20  # an image file or upload
MAX_IMAGE_PIXELS = 8192 * 8192  # the camera's own limit; larger images are refused before decoding
MAX_COST_VALUES = 1 << 27  # labels × pixels of a cost volume: ≈ 0.5 GiB per float32 copy, a few copies
IMAGE_FORMATS = ("PNG", "JPEG", "TIFF", "BMP", "GIF", "WEBP")  # no format that runs another program
MANIFEST = ".workbench-set.json"  # written last into every result set: what belongs to it

# the process umask, read once (os.umask can only be read by setting it); outputs get
# 0666 & ~umask like any file the user makes, not mkstemp's private 0600
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _error(message: str, path, hint: str | None = None):
    from .psml.errors import PSMLError

    return PSMLError(message, file=str(path), hint=hint)


# -- reading -------------------------------------------------------------------------------------
def read_bytes_limited(path: str | os.PathLike, limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; anything else is a PSMLError.

    Opened without blocking and checked to be a regular file first, so a FIFO or a device
    (``/dev/zero``) is refused at once instead of hanging or filling memory."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise _error(f"{what} file not found", path) from None
    except IsADirectoryError:
        raise _error(f"{what} path is a folder, not a regular file", path) from None
    except ValueError:  # a NUL byte in the path
        raise _error(f"{what} path contains a NUL byte", repr(str(path))) from None
    except OSError as e:
        raise _error(f"cannot read {what} file: {e.strerror or e}", path) from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            kind = "folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "FIFO, device or socket"
            raise _error(f"{what} path is a {kind}, not a regular file", path)
        with os.fdopen(fd, "rb") as f:
            fd = -1
            data = f.read(limit + 1)
    except OSError as e:
        raise _error(f"cannot read {what} file: {e.strerror or e}", path) from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(data) > limit:
        raise _error(f"{what} file is larger than {limit >> 20} MiB", path,
                     hint=f"is this really a {what} file?")  # fmt: skip
    return data


def read_toml(path: str | os.PathLike, what: str) -> dict:
    """A TOML file (at most 1 MiB of UTF-8) as a dict; any problem names the file and line."""
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    data = read_bytes_limited(path, MAX_TEXT_BYTES, what)
    try:
        return tomllib.loads(data.decode("utf-8").removeprefix("\ufeff"))
    except UnicodeDecodeError as e:
        raise _error(f"not UTF-8 text (byte {e.start})", path) from None
    except tomllib.TOMLDecodeError as e:
        from .psml.errors import PSMLError

        line, col = getattr(e, "lineno", None), getattr(e, "colno", None)
        msg = str(e)
        if line is None and (m := re.search(r" \(at line (\d+), column (\d+)\)$", msg)):  # before 3.14
            line, col, msg = int(m[1]), int(m[2]), msg[: m.start()]
        raise PSMLError(f"bad TOML: {msg}", file=str(path), line=line, column=col) from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise _error("arrays or tables nested too deeply; no scene or camera file needs more "
                     "than a few levels", path) from None  # fmt: skip


def open_image(data: bytes, name: str, *, shape: tuple[int, int] | None = None, check=None) -> Image.Image:
    """Decode image bytes, refusing a decompression bomb (or a size other than ``shape``, (H, W),
    or one ``check(width, height)`` gives a reason against) from the header, before any pixel is
    decoded."""
    from .psml.errors import PSMLError

    if len(data) > MAX_IMAGE_BYTES:
        raise _error(f"image is larger than {MAX_IMAGE_BYTES >> 20} MiB", name)
    try:
        im = Image.open(_io.BytesIO(data), formats=IMAGE_FORMATS)
        w, h = im.size
        if w * h > MAX_IMAGE_PIXELS:
            raise _error(f"image is {w}×{h} pixels, more than the {MAX_IMAGE_PIXELS:,} allowed", name)
        if shape is not None and (h, w) != tuple(shape):
            raise _error(f"image is {w}×{h}; the scene's camera is {shape[1]}×{shape[0]}", name,
                         hint="use an image of the camera's size")  # fmt: skip
        if check is not None and (why := check(w, h)):
            raise _error(why, name)
        im.load()
        return im
    except Image.DecompressionBombError:
        raise _error("image is a decompression bomb (far more pixels than bytes)", name) from None
    except PSMLError:
        raise
    except Image.UnidentifiedImageError:
        raise _error("not an image this reads", name, hint="use PNG, JPEG or TIFF") from None
    except Exception as e:  # PIL raises many kinds for broken files
        raise _error(f"cannot read image: {e}", name, hint="use PNG, JPEG or TIFF") from None


def read_image(path: str | os.PathLike, *, mode: str | None = None,
               shape: tuple[int, int] | None = None, check=None) -> np.ndarray:  # fmt: skip
    """Read an image as an array (``mode`` as in PIL: "L", "RGB", "RGBA"); errors name the file.
    ``shape`` (H, W): any other size is refused from the header, before decoding; so is a size
    ``check(width, height)`` returns a reason against."""
    im = open_image(read_bytes_limited(path, MAX_IMAGE_BYTES, "image"), str(path), shape=shape, check=check)
    if mode is not None and im.mode != mode:
        im = im.convert(mode)
    return np.asarray(im).copy()


def gray01(im: Image.Image, name: str) -> np.ndarray:
    """(H, W) float32 in [0, 1] from a gray-scale-meaning image in any common PIL mode: white = 1.

    1-bit, 8-bit, palette and colour images (the mean of R, G, B), 16-bit integers (÷ 65535)
    and floats already in [0, 1]; anything else is refused rather than guessed.
    """
    mode = im.mode
    if mode == "1":
        return np.asarray(im, dtype=np.float32)
    if mode in ("L", "LA", "La"):
        return np.asarray(im.getchannel(0), dtype=np.float32) / 255.0
    if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.asarray(im).astype(np.float32) / 65535.0
    if mode == "I":  # Pillow opens a 16-bit gray PNG as 32-bit "I"; other 32-bit images are ambiguous
        a = np.asarray(im)
        if im.format != "PNG" or a.min() < 0 or a.max() > 65535:
            raise _error("32-bit integer image: its scale is unknown", name,
                         hint="save likelihoods as 8- or 16-bit gray PNG, or as floats in 0..1")  # fmt: skip
        return a.astype(np.float32) / 65535.0
    if mode == "F":
        a = np.asarray(im, dtype=np.float32)
        if not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
            raise _error("floating-point image with values outside 0..1", name,
                         hint="a likelihood image holds probabilities: 0 (unlikely) to 1 (likely)")  # fmt: skip
        return a.copy()
    if mode in ("P", "PA", "RGB", "RGBA", "RGBX", "RGBa", "CMYK", "YCbCr"):
        rgb = np.asarray(im.convert("RGB"), dtype=np.float32)
        return rgb.mean(axis=2) / 255.0
    raise _error(f"unsupported image mode {mode!r}", name, hint="use a gray-scale or RGB PNG")


# -- writing -------------------------------------------------------------------------------------
def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "folder"
    if stat.S_ISFIFO(mode):
        return "FIFO"
    if stat.S_ISSOCK(mode):
        return "socket"
    return "device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "special file"


def check_file_out(path: str | os.PathLike, option: str | None = None) -> Path:
    """The file a write of ``path`` replaces, or a PSMLError before anything is written.

    A new name, or a regular file (replaced whole); a symbolic link to a regular file is written
    through: the file it names is replaced and the link kept. A folder, FIFO, device or socket
    (or a link to one, or to nothing) is refused: replacing it would leave its reader waiting, or
    put a regular file where a device was. ``option``: how the command line names the path."""
    path = Path(path)
    todo = (f"give {option} the path of a file (a new name, or a regular file to replace)" if option
            else "write to another file or folder")
    try:
        st = os.stat(path)  # through links
    except FileNotFoundError:
        if path.is_symlink():
            raise _error(f"the output path is a symbolic link to nothing; remove the link, or {todo}", path) from None
        st = None
    except NotADirectoryError:  # a file where a folder of the path should be: said below
        st = None
    except ValueError:
        raise _error("the output path contains a NUL byte", repr(str(path))) from None
    except OSError as e:  # a link loop, no permission
        raise _error(f"cannot write here ({e.strerror or e}); {todo}", path) from None
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            link = "a symbolic link to " if path.is_symlink() else ""
            raise _error(f"the output path is {link}a {_kind(st.st_mode)}, not a regular file; {todo}", path)
        target = Path(os.path.realpath(path)) if path.is_symlink() else path
        if not os.access(target.parent, os.W_OK | os.X_OK):
            raise _error(f"cannot write in {target.parent}; {todo} in a folder you can write", path)
        return target
    _check_parents(path, f"; {todo}", f"; {todo} in a folder you can write")
    return path


def _check_parents(path: Path, todo: str, writable: str, hint: str | None = None, hint_w: str | None = None) -> None:
    """The nearest existing folder above ``path`` must be a folder one can write in."""
    for up in path.absolute().parents:
        if up.exists():
            if not up.is_dir():
                raise _error(f"{up} is a file, so no folder can be made under it{todo}", path, hint=hint)
            if not os.access(up, os.W_OK | os.X_OK):
                raise _error(f"cannot write in {up}{writable}", path, hint=hint_w)
            return


def _atomic(path: str | os.PathLike, data: bytes) -> Path:
    target = check_file_out(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    return _atomic(path, data)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return _atomic(path, text.encode("utf-8"))


def printable(text: str) -> str:
    """``text`` as UTF-8 can hold it: a path's undecodable bytes (os.fsdecode's surrogates) shown
    as ``\\udcff`` rather than failing the write of a finished result."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def write_json_atomic(path: str | os.PathLike, obj) -> Path:
    """Strict JSON: a NaN or infinity is a ValueError, never an unreadable file."""
    return _atomic(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode("utf-8"))


def image_bytes(array: np.ndarray, fmt: str = "PNG") -> bytes:
    """Encode an (H, W), (H, W, 3) or (H, W, 4) uint8 array."""
    buf = _io.BytesIO()
    im = array if isinstance(array, Image.Image) else Image.fromarray(np.ascontiguousarray(array))
    im.save(buf, format=fmt)
    return buf.getvalue()


def write_image_atomic(path: str | os.PathLike, array: np.ndarray) -> Path:
    return _atomic(path, image_bytes(array, "PNG"))


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


def child(folder: str | os.PathLike, *parts: str) -> Path:
    """``folder/part/...`` for plain names only: a name from input (a label) can never reach
    outside ``folder``."""
    for p in parts:
        if not _NAME.fullmatch(p) or ".." in p:
            raise ValueError(f"{p!r} is not a plain file name")
    return Path(folder).joinpath(*parts)


# -- result sets ---------------------------------------------------------------------------------
def _files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() or p.is_symlink()}


def _manifest(folder: Path) -> set[str]:
    """The files an earlier set's manifest lists; empty unless every entry is a plain relative
    path inside ``folder`` (a manifest that names anything else is not ours, and is ignored)."""
    try:
        files = json.loads(read_bytes_limited(folder / MANIFEST, MAX_TEXT_BYTES, "manifest"))["files"]
    except Exception:  # missing, unreadable or not our format: no earlier set
        return set()
    ok = isinstance(files, list) and all(
        isinstance(f, str) and f and not f.startswith("/") and "\\" not in f and "\x00" not in f
        and all(part not in ("", ".", "..") for part in f.split("/")) for f in files)  # fmt: skip
    return set(files) if ok else set()


def _owned(out: Path) -> bool:
    """Whether ``out`` holds an earlier result set and nothing else (so it may be replaced whole)."""
    if out.is_symlink() or not (out / MANIFEST).is_file():
        return False
    present = _files_under(out) - {MANIFEST}
    return present <= _manifest(out)


def _inside(out: Path, f: str) -> bool:
    """``out/f`` is reached without following a symbolic link out of ``out``."""
    return (out / f).parent.resolve().is_relative_to(out.resolve()) and not (out / f).is_symlink()


def check_out(out: str | os.PathLike) -> Path:
    """``out`` as a Path if a result set can go there, else the error :func:`result_set` would
    raise after the work: the command line calls this first, before any fit."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise _error("the output path is a file, not a folder", out, hint="give --out a folder")
    if out.is_symlink() and not out.exists():
        raise _error("the output path is a symbolic link to nothing", out,
                     hint="remove the link, or give --out a folder")  # fmt: skip
    _check_parents(out, "", "", hint="give --out a folder path", hint_w="give --out a folder you can write")
    return out


@contextlib.contextmanager
def result_set(out: str | os.PathLike) -> Iterator[Path]:
    """Stage a command's output files in a hidden sibling folder; on success move them into
    ``out`` as one set, on failure (or Ctrl-C) leave ``out`` as it was.

    ``out`` absent, or holding an earlier result set and nothing else: it is replaced whole (a
    rename), so stale files (``camera.toml`` of an earlier ``--fit-view`` run) go too. Any other
    folder (empty, or holding files of the user's, such as a scene's ``likelihood/``) is never
    renamed: the new files are moved in one by one, files of the earlier set that this one lacks
    are removed, and the manifest is written last.
    """
    out = check_out(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    except OSError as e:  # read-only, /proc, no permission: say so for the path the user gave
        raise _error(f"cannot write here ({e.strerror or e})", out, hint="give --out a folder you can write") from None
    try:
        yield stage
        _commit(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _commit(stage: Path, out: Path) -> None:
    files = sorted(_files_under(stage))
    for d in [stage, *(p for p in stage.rglob("*") if p.is_dir())]:
        os.chmod(d, 0o777 & ~_UMASK)
    write_json_atomic(stage / MANIFEST, {"files": files})
    if not out.exists():
        os.rename(stage, out)
    elif _owned(out):
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.rename(out, old / "set")
        os.rename(stage, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        for f in files:  # never through a link (``out/masks -> /elsewhere``)
            if not _inside(out, f):
                raise _error(f"{f} would be written through a symbolic link out of the output folder", out,
                             hint="remove the link, or choose another --out")  # fmt: skip
        before = _manifest(out)
        (out / MANIFEST).unlink(missing_ok=True)  # the set is incomplete until the manifest is back
        for stale in before - set(files):
            if _inside(out, stale):
                (out / stale).unlink(missing_ok=True)
        for f in files:
            (out / f).parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / f, out / f)
        os.replace(stage / MANIFEST, out / MANIFEST)
