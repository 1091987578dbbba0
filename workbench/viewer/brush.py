"""Painting scribbles in the 3D view, ilastik-style: every stroke retrains a classifier on the
strokes so far, and the likelihoods, the overlay and the energy follow at once.

Gestures (the photo hangs in the scene camera's frustum; "Look through camera" lines it up):
**Shift+click** paints a disc of the brush radius, **Shift+drag** fills a box, in the label
chosen in the Paint tab; the label "(erase)" clears. Strokes arrive on viser's threads; the
classifier runs on its own :class:`~.worker.Newest` thread, so strokes made while it trains are
folded into the next training instead of queueing.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from ..classify import classify_strokes, make_classifier, photo_size_error, scribble_palette
from .inputs import InputError, fenced, finite
from .paint import ERASE, Scribbles, draw_scribbles, pixel_of_ray, screen_ray
from .worker import Newest


@dataclass(frozen=True)
class Stroke:
    """A gesture in photo pixels: a disc (``a`` centre, ``radius``) or a box (corners a, b)."""

    label: int
    a: tuple[float, float]
    b: tuple[float, float] | None = None
    radius: float = 0.0


class Brush:
    """The scribbles of the scene on screen and the classifier they train."""

    def __init__(self, app) -> None:
        self.app = app
        self.scribbles: Scribbles | None = None
        self._serial = -1
        self._features: tuple[object, np.ndarray] | None = None  # (image it belongs to, features)
        self._before: tuple | None = None
        self._lock = threading.Lock()
        self.last_ms: float | None = None  # stroke → likelihoods, the last time
        self._worker = Newest(self._train, "workbench-classify")
        self.idle = self._worker.idle
        server = app.server
        server.scene.on_click(modifier="shift")(self._on_click)
        server.scene.on_rect_select(modifier="shift")(self._on_rect)

    def reset(self, serial: int, shape: tuple[int, int]) -> None:
        """A new scene or photo: forget the strokes (they belonged to the old image)."""
        with self._lock:
            self.scribbles, self._serial = Scribbles(*shape), serial
            self._before = None  # (photo, likelihood, guide) before the strokes' first classifier

    def targets(self) -> np.ndarray | None:
        s = self.scribbles
        return s.targets() if s is not None and s.painted() else None

    def decorate(self, image: np.ndarray, labels: tuple[str, ...]) -> np.ndarray:
        """The overlay with the strokes drawn in the scribble colours."""
        t = self.targets()
        return image if t is None or t.shape != image.shape[:2] else draw_scribbles(image, t, scribble_palette(labels))

    # -- gestures -------------------------------------------------------------------------------
    def _on_click(self, event) -> None:
        self._guard(lambda: self._click(event))

    def _on_rect(self, event) -> None:
        self._guard(lambda: self._rect(event))

    def _guard(self, action) -> None:
        try:
            action()
        except InputError as e:  # our own message, from checked parts
            self.app.panels.paint_status(f"**Not painted**: {e}")
        except Exception as e:  # a page event must never kill viser's callback thread
            self.app.panels.paint_status(f"**Not painted** ({type(e).__name__}):\n{fenced(str(e))}")

    def _click(self, event) -> None:
        label, radius = self.app.panels.brush_settings()
        st = self.app.state
        o, d = finite(event.ray_origin, 3, "ray origin"), finite(event.ray_direction, 3, "ray direction")
        xy = pixel_of_ray(st.shown.camera, self.app.photo_depth, o, d)
        self.paint(Stroke(label, self._checked(xy), radius=radius), t0=time.perf_counter())

    def _rect(self, event) -> None:
        label, _ = self.app.panels.brush_settings()
        cam, c = self.app.state.shown.camera, event.client.camera
        corners = []
        pose = finite(c.position, 3, "camera position"), finite(c.wxyz, 4, "camera rotation")
        fov, aspect = finite([c.fov, c.aspect], 2, "camera fov and aspect")
        for sxy in (event.screen_min, event.screen_max):
            o, d = screen_ray(*pose, fov, aspect, finite(sxy, 2, "screen point"))
            corners.append(self._checked(pixel_of_ray(cam, self.app.photo_depth, o, d)))
        self.paint(Stroke(label, corners[0], corners[1]), t0=time.perf_counter())

    @staticmethod
    def _checked(xy) -> tuple[float, float]:
        if xy is None or not np.isfinite(xy).all():
            raise InputError("the stroke misses the photo plane: click on the photo (Look through camera helps)")
        return float(xy[0]), float(xy[1])

    # -- strokes → likelihoods ------------------------------------------------------------------
    def paint(self, stroke: Stroke, t0: float | None = None) -> bool:
        """Apply a stroke (photo pixels) and retrain; False if it lies outside the photo."""
        with self._lock:
            s, serial = self.scribbles, self._serial
        if s is None:
            return False
        hit = s.disc(stroke.a, stroke.radius, stroke.label) if stroke.b is None else s.box(stroke.a, stroke.b, stroke.label)
        if not hit:
            self.app.panels.paint_status("**Not painted**: the stroke lies outside the photo")
            return False
        self._changed(serial, t0)
        return True

    def undo(self) -> bool:
        s = self.scribbles
        if s is None or not s.undo():
            return False
        self._changed(self._serial, time.perf_counter())
        return True

    def clear(self) -> None:
        s = self.scribbles
        if s is not None and s.clear():
            self._changed(self._serial, None)

    def _changed(self, serial: int, t0: float | None) -> None:
        self.app.rerender()  # the strokes on the overlay, drawn by the render worker
        self._worker.post((serial, t0 or time.perf_counter()))

    def features(self, image: np.ndarray, kind: str) -> np.ndarray:
        """The classifier's features of ``image``, computed once per photo and kind."""
        with self._lock:
            if self._features is not None and self._features[0][0] is image and self._features[0][1] == kind:
                return self._features[1]
        f = make_classifier(kind, ("a", "b")).features(image)
        with self._lock:
            self._features = ((image, kind), f)
        return f

    def _train(self, item: tuple[int, float]) -> None:
        serial, t0 = item
        try:
            self._train_checked(serial, t0)
        except Exception as e:  # keep the worker alive; say what went wrong
            self.app.panels.paint_status(f"**Classifier failed** ({type(e).__name__}):\n{fenced(str(e))}")

    def _train_checked(self, serial: int, t0: float) -> None:
        st = self.app.state
        t = self.targets()
        if st.serial != serial:
            return
        present = np.unique(t[t >= 0]) if t is not None else ()
        if len(present) < 2:  # cleared, or undone to one label: no classifier, so none of its likelihoods
            back = " The likelihoods from before painting are back." if self._restore(serial, st) else ""
            if len(present):
                only = st.scene.labels[present[0]]
                self.app.panels.paint_status(f"Painted {int((t >= 0).sum())} pixels of **{only}**; paint a second "
                                             f"label to classify.{back}")  # fmt: skip
            elif back:
                self.app.panels.paint_status(f"No strokes left.{back}")
            return
        kind = self.app.panels.classifier_kind()
        image = st.shown.image
        if why := photo_size_error(image.shape[1], image.shape[0]):
            self.app.panels.paint_status(f"Not classified: {why}.")
            return
        before = (image, st.shown.likelihood, self.app.guide)
        feats = self.features(image, kind)
        prob, _ = classify_strokes(image, t, st.scene.labels, kind, features=feats)
        # image=: dropped if another photo is shown by now (a view switch, an upload)
        if self.app.set_likelihood(prob, serial, scribbles=True, image=image):
            with self._lock:
                self._before = self._before or before
            self.last_ms = (time.perf_counter() - t0) * 1e3
            names = ", ".join(st.scene.labels[k] for k in present)
            self.app.panels.paint_status(f"Likelihoods from a **{kind}** on {int((t >= 0).sum())} painted pixels "
                                         f"({names}): {self.last_ms:.0f} ms after the stroke.")  # fmt: skip

    def _restore(self, serial: int, st) -> bool:
        """Put back the shown photo's likelihoods (and learned guide) from before its strokes."""
        with self._lock:
            b = self._before
        if b is None or b[0] is not st.shown.image or not self.app.restore_likelihood(b[1], b[2], serial, b[0]):
            return False
        with self._lock:
            if self._before is b:
                self._before = None
        return True

    def close(self) -> None:
        self._worker.close()


__all__ = ["ERASE", "Brush", "Stroke"]
