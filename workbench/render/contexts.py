"""The process's OSMesa contexts, shared by every renderer (ours and pyrender's): one GL caller
at a time (:data:`LOCK`), and no context destroyed while another thread has it current.

Mesa flushes a thread's current context when that thread makes another one current, so a
context destroyed while another living thread still has it current crashes that thread's next
bind (a segfault in CI, 2026-12-21: a renderer collected on a worker thread while the main
thread had last drawn with it; the same with a pyrender renderer closed on another thread).
Renderers therefore bind through :func:`bind` (which records which context each thread has
current) and free through :func:`destroy`, which waits while another living thread holds the
context; such a context is freed at the next :func:`bind` after it is let go, by any thread.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

LOCK = threading.RLock()  # one GL caller at a time, across every renderer in the process

_CURRENT: dict[threading.Thread, object] = {}  # thread → the platform it made current last
_DOOMED: list[tuple[object, Callable[[], None]]] = []  # (platform, what frees it)
_REAPING = False  # a collection while reaping may close another renderer: it only joins _DOOMED


def import_pyrender():
    """pyrender, or a RuntimeError that says what to install."""
    try:
        import pyrender
    except Exception as e:  # an ImportError, or OpenGL failing to find libOSMesa
        raise RuntimeError(
            f"pyrender/OSMesa is not available ({e}). Install the system library with "
            "`apt-get install -y libosmesa6` and set PYOPENGL_PLATFORM=osmesa before importing."
        ) from None
    return pyrender


def osmesa_platform(width: int = 1, height: int = 1):
    """A new OSMesa context (pyrender's platform object: ``_context``, ``_buffer``), not bound."""
    import_pyrender()
    from pyrender.platforms.osmesa import OSMesaPlatform

    platform = OSMesaPlatform(width, height)
    platform.init_context()
    return platform


def bind(platform) -> None:
    """Make ``platform``'s context current on this thread (under :data:`LOCK`), then free any
    closed context no other living thread holds any more."""
    _make_current(platform)
    _CURRENT[threading.current_thread()] = platform
    _reap()


def destroy(platform, free: Callable[[], None] | None = None) -> None:
    """Free ``platform``'s context now, or once no other living thread has it current. ``free``
    (default: bind it and destroy it) is how; pyrender's ``OffscreenRenderer.delete`` for one."""
    with LOCK:
        if platform is None or platform._context is None:
            return
        _DOOMED.append((platform, free or (lambda: (_make_current(platform), platform.delete_context()))))
        _reap()


def waiting() -> int:
    """How many closed contexts wait for another thread to let go of them."""
    return len(_DOOMED)


@contextlib.contextmanager
def offscreen(width: int, height: int) -> Iterator:
    """A pyrender ``OffscreenRenderer`` for one thread's use inside the block (under
    :data:`LOCK`), recorded as current and freed through :func:`destroy` after it."""
    pyrender = import_pyrender()
    with LOCK:
        r = pyrender.OffscreenRenderer(width, height)  # creating it made its context current
        try:
            bind(r._platform)
            yield r
        finally:
            destroy(r._platform, r.delete)


def _make_current(platform) -> None:
    from OpenGL import GL
    from OpenGL.osmesa import OSMesaMakeCurrent

    # pyrender's own make_current does this inside an `assert`, which `python -O` would skip
    if not OSMesaMakeCurrent(platform._context, platform._buffer, GL.GL_UNSIGNED_BYTE,
                             platform.viewport_width, platform.viewport_height):  # fmt: skip
        raise RuntimeError("OSMesaMakeCurrent failed")


def _reap() -> None:
    """Free each doomed context that no other living thread has current (under :data:`LOCK`).
    Mesa wants a context current to destroy it and leaves none current after; this thread's
    previous one is bound again. Threads are keyed as objects: a new thread may reuse an id."""
    global _REAPING
    if not _DOOMED or _REAPING:
        return
    _REAPING = True
    try:
        me = threading.current_thread()
        mine = _CURRENT.get(me)
        while True:  # until nothing more can go (a collection meanwhile may doom another)
            for t in [t for t in list(_CURRENT) if not t.is_alive()]:  # its current context ended with it
                _CURRENT.pop(t, None)
            held = [p for t, p in list(_CURRENT.items()) if t is not me]
            ready = [d for d in list(_DOOMED) if not any(d[0] is p for p in held)]
            if not ready:
                break
            for d in ready:
                _DOOMED[:] = [x for x in _DOOMED if x is not d]
                d[1]()
                _CURRENT.pop(me, None)
        if mine is not None and mine._context is not None and me not in _CURRENT:
            _make_current(mine)  # this thread's context before, if it still lives
            _CURRENT[me] = mine
    finally:
        _REAPING = False


__all__ = ["LOCK", "bind", "destroy", "import_pyrender", "offscreen", "osmesa_platform", "waiting"]
