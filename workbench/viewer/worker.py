"""The workbench's worker threads: each runs the newest request posted to it."""

from __future__ import annotations

import threading


class Newest:
    """A thread that runs ``work`` on the newest item posted: an item still waiting when a newer
    one comes is dropped (slider moves, Apply clicks), so requests never pile up."""

    def __init__(self, work, name: str) -> None:
        self._work, self._item, self._closing = work, None, False
        self._lock, self._wake = threading.Lock(), threading.Event()
        self.idle = threading.Event()  # set while nothing waits or runs
        self.idle.set()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def waiting(self) -> bool:
        return self._item is not None

    def post(self, item) -> None:
        with self._lock:
            self._item = item
            self.idle.clear()
        self._wake.set()

    def drop(self):
        """Forget the item waiting (not the one running); returns it, or None."""
        with self._lock:
            item, self._item = self._item, None
        self._wake.set()  # so that ``idle`` is set again if nothing runs
        return item

    def _run(self) -> None:
        while not self._closing:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                item, self._item = self._item, None
            try:
                if item is not None:
                    self._work(item)
            finally:
                with self._lock:
                    if self._item is None:
                        self.idle.set()

    def close(self) -> None:
        self._closing = True
        self._wake.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=30)


__all__ = ["Newest"]
