"""Values from the browser page are untrusted: each is checked against what the server offered.

A page (or anything speaking viser's protocol) can send any value for any widget, and can even
rewrite a widget's own ``options``/``min``/``max``; so the checks here compare with the server's
own copies, never with the widget's.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ..io import open_image, printable
from ..psml import PSMLError

MAX_UPLOAD_BYTES = 64 << 20


class InputError(ValueError):
    """A value from the page that the server did not offer; the message says what is allowed."""


def choice(value: object, options: tuple[str, ...], what: str) -> str:
    if not isinstance(value, str) or value not in options:
        raise InputError(f"{what}: `{shown(value)}` is not one of the offered choices")
    return value


def number(value: object, lo: float, hi: float, what: str) -> float:
    """A finite number within [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{what} must be a number")
    v = float(value)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise InputError(f"{what} must be a finite number in [{lo:g}, {hi:g}], got {v:g}")
    return v


def vector(values, lower: np.ndarray, upper: np.ndarray, what: str = "θ") -> np.ndarray:
    """Slider values: finite and inside the parameters' own bounds (not the sliders' props)."""
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be numbers") from None
    tol = 1e-9 * np.maximum(1.0, np.abs(upper - lower))
    if v.shape != lower.shape or not np.isfinite(v).all() or (v < lower - tol).any() or (v > upper + tol).any():
        raise InputError(f"{what} must be {len(lower)} finite numbers within the parameters' bounds")
    return np.clip(v, lower, upper)


def finite(value: object, n: int, what: str) -> np.ndarray:
    """``n`` finite numbers (a ray, a screen point, a camera pose sent by the page)."""
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be {n} numbers") from None
    if v.shape != (n,) or not np.isfinite(v).all():
        raise InputError(f"{what} must be {n} finite numbers")
    return v


def inside(root: Path, text: object, what: str = "folder") -> Path:
    """``text`` as a path inside ``root`` (relative to it, or absolute but within it)."""
    if not isinstance(text, str) or not text.strip() or "\x00" in text or len(text) > 1024:
        raise InputError(f"{what}: give the name of a folder inside {shown(root)}")
    root = root.resolve()
    try:
        resolved = (root / text.strip()).resolve()  # an absolute path replaces root; symlinks are followed
    except (OSError, RuntimeError):  # a symlink loop
        raise InputError(f"{what} `{shown(text.strip())}` cannot be resolved (a symlink loop?)") from None
    if not resolved.is_relative_to(root) or resolved == root:
        raise InputError(f"{what} `{shown(text.strip())}` is outside {shown(root)}: the workbench writes only "
                         "into folders inside it (start `workbench serve --root DIR` to change that)")  # fmt: skip
    return resolved


def limit_uploads(server, max_bytes: int = MAX_UPLOAD_BYTES) -> None:
    """Drop an upload as soon as it declares, or sends, more than ``max_bytes``.

    viser buffers every part of an upload in memory before any callback sees it; these
    handlers run right after viser's own for each upload message and forget the transfer, so
    later parts are ignored (viser's internals: checked by the tests for the pinned version)."""
    from viser import _messages

    states = server.gui._current_file_upload_states

    def start(_client, message) -> None:
        if message.size_bytes > max_bytes or message.part_count > max_bytes // 1024 + 1:
            states.pop(message.transfer_uuid, None)

    def part(_client, message) -> None:
        state = states.get(message.transfer_uuid)
        if state is not None and state["transferred_bytes"] > min(max_bytes, state["total_bytes"]):
            states.pop(message.transfer_uuid, None)

    server._websock_server.register_handler(_messages.FileTransferStartUpload, start)
    server._websock_server.register_handler(_messages.FileTransferPart, part)


def encodable_messages(server) -> None:
    """Make every string the server sends the page valid UTF-8: a file name's undecodable bytes
    (os.fsdecode's surrogates, in a scene folder's name, a classifier file's or an error naming
    either) are shown as ``\\udce9``. Else msgpack refuses the message and viser drops the
    page's connection, again on each reconnect: the page never shows its controls. Wraps the
    one function viser sends through (its internals, checked by the tests for the pinned version)."""
    ws = server._websock_server
    send = ws.queue_message

    def queue_message(message) -> None:
        _clean_fields(message)
        send(message)

    ws.queue_message = queue_message


def _clean_fields(obj) -> None:
    for name, value in getattr(obj, "__dict__", {}).items():
        clean = _encodable(value)
        if clean is not value:
            object.__setattr__(obj, name, clean)


def _encodable(value):
    """``value`` with every string in it UTF-8 encodable (dataclasses cleaned in place)."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
            return value
        except UnicodeEncodeError:
            return printable(value)
    if isinstance(value, (tuple, list, dict)):
        items = list(value.items()) if isinstance(value, dict) else list(value)
        out = [_encodable(v) for v in items]
        if all(a is b for a, b in zip(out, items)):
            return value
        return dict(out) if isinstance(value, dict) else type(value)(out)
    if hasattr(value, "__dataclass_fields__") and not isinstance(value, type):
        _clean_fields(value)
    return value


# letters and digits of any script (a folder named `dé` is shown as itself, not `d_`); no markup,
# control, format (bidirectional overrides) or combining characters, no undecodable bytes' surrogates
_SAFE = re.compile(r"[^\w._ ()+/:-]")


def shown(name: object, limit: int = 120) -> str:
    """A name (or path) safe inside markdown backticks: letters, digits and a few plain marks
    only (anything else becomes ``_``), at most ``limit`` characters."""
    text = _SAFE.sub("_", str(name))
    return text[:limit] + ("…" if len(text) > limit else "")


def fenced(text: str) -> str:
    """``text`` in a markdown code fence that nothing inside can close."""
    run = max((len(m) for m in re.findall(r"`+", text)), default=0)
    fence = "`" * max(3, run + 1)
    return f"{fence}\n{text}\n{fence}"


def upload_image(name: str, content: bytes, shape: tuple[int, int]):
    """An uploaded image of the camera's size (H, W), decoded (PIL): bombs, other sizes and
    non-images are refused with a message that names the upload."""
    label = shown(name)
    if len(content) > MAX_UPLOAD_BYTES:
        raise InputError(f"`{label}` is larger than {MAX_UPLOAD_BYTES >> 20} MiB")
    try:
        return open_image(content, label, shape=shape)
    except PSMLError as e:
        raise InputError(f"`{label}`: {e.message}") from None


def read_upload(name: str, content: bytes, shape: tuple[int, int], mode: str) -> np.ndarray:
    """:func:`upload_image` as an array in PIL ``mode``."""
    im = upload_image(name, content, shape)
    return np.asarray(im.convert(mode) if im.mode != mode else im).copy()
