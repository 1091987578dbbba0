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
import sys
import threading
import warnings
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
    """Make ``platform``'s context current on this thread, then free any closed context no other
    living thread holds any more."""
    with LOCK:
        _make_current(platform)
        _CURRENT[threading.current_thread()] = platform
        _reap()


def destroy(platform, free: Callable[[], None] | None = None) -> None:
    """Free ``platform``'s context now, or once no other living thread has it current. ``free``
    (default: bind it and destroy it) is how: a pyrender renderer's also deletes its GL objects."""
    with LOCK:
        if platform is None or platform._context is None:
            return
        _DOOMED.append((platform, free or (lambda: (_make_current(platform), platform.delete_context()))))
        _reap()


def waiting() -> int:
    """How many closed contexts wait for another thread to let go of them."""
    return len(_DOOMED)


def offscreen_renderer(width: int, height: int):
    """pyrender's ``OffscreenRenderer``, its contexts bound and freed through this module: its
    own ``delete`` destroys the context at once, and runs from its ``__del__`` (on whichever
    thread collects it, also for a reference cycle, where a finalizer of ours cannot stop it) and
    from ``render`` when the size changes (OSMesa has no resizable framebuffer, so pyrender makes
    a new context). Use it under :data:`LOCK`, on one thread at a time."""
    with LOCK:
        return _offscreen_class()(width, height)


@contextlib.contextmanager
def offscreen(width: int, height: int) -> Iterator:
    """:func:`offscreen_renderer` for one thread's use inside the block, which holds
    :data:`LOCK` throughout (so it must not wait for another thread that renders); freed after."""
    with LOCK:
        r = offscreen_renderer(width, height)
        try:
            yield r
        finally:
            r.delete()


_OFFSCREEN = None


def _offscreen_class():
    global _OFFSCREEN
    if _OFFSCREEN is None:
        pyrender = import_pyrender()

        class Offscreen(pyrender.OffscreenRenderer):
            def _create(self) -> None:
                super()._create()  # a new context, made current by pyrender: recorded
                bind(self._platform)

            def delete(self) -> None:
                p, r = getattr(self, "_platform", None), getattr(self, "_renderer", None)
                self._platform = self._renderer = None
                destroy(p, lambda: _free_pyrender(p, r))

        _OFFSCREEN = Offscreen
    return _OFFSCREEN


def _free_pyrender(platform, renderer) -> None:
    _make_current(platform)
    if renderer is not None:
        renderer.delete()  # its buffers, textures and programs, in their own context
    platform.delete_context()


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
            # a thread's current context ends with it. A thread not started by `threading` is a
            # dummy, always "alive": its context is kept (a leak), since its Python frame may go
            # while the thread, with the context current, lives on
            for t in [t for t in list(_CURRENT) if not t.is_alive()]:
                _CURRENT.pop(t, None)
            held = [p for t, p in list(_CURRENT.items()) if t is not me]
            ready = [d for d in list(_DOOMED) if not any(d[0] is p for p in held)]
            if not ready:
                break
            for d in ready:
                _DOOMED[:] = [x for x in _DOOMED if x is not d]
                try:
                    d[1]()
                except Exception as e:  # not the business of whichever render reaps it
                    if not sys.is_finalizing():  # at exit the process frees them all anyway
                        warnings.warn(f"an OSMesa context could not be freed: {e}", RuntimeWarning, stacklevel=2)
                _CURRENT.pop(me, None)
        if mine is not None and mine._context is not None and me not in _CURRENT:
            _make_current(mine)  # this thread's context before, if it still lives
            _CURRENT[me] = mine
    finally:
        _REAPING = False


__all__ = ["LOCK", "bind", "destroy", "import_pyrender", "offscreen", "offscreen_renderer", "osmesa_platform", "waiting"]
