"""The browser workbench: model, camera frustum and photo in 3D; θg sliders; fitting; grammar
editing; painting scribbles; scenes. A thin layer over the Python API the CLI uses.

Threads: GUI callbacks only validate and post; one render worker derives, renders and scores the
latest θ (stale requests are dropped); Apply, Run and the stroke classifier have a thread each.
What they share is one :class:`Session` (scene + objective), replaced whole under ``lock``: every
change (a new grammar, an upload, a stroke, another scene) is built from the session current at
commit time, so none is lost. Every browser tab shows this one state (see the README).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import viser

from ..camera import Camera
from ..fit import objective_for, shots
from ..io import printable
from ..joint import JointObjective, combined
from ..likelihood import from_probabilities
from ..model import Model
from ..objective import Objective
from ..psml import DerivationCancelled, Limits, PSMLError
from ..scene import Scene, load_scene, scene_file
from .brush import Brush
from .drawing import (
    LearnedGuide,
    ModelNodes,
    ViewFrusta,
    draw_frustum,
    draw_grid,
    look_through,
    photo_depth,
    place_cameras,
    view_image,
)
from .files import Files
from .fitting import FitRequest, Fitter
from .guard import Access, check_bindable, guarded_server
from .inputs import InputError, encodable_messages, inside, limit_uploads, shown
from .page import PANEL_QUOTE
from .panels import Panels
from .worker import Newest

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
APPLY_LIMITS = Limits(max_seconds=10.0)  # grammar text from the page: bounded in time too
APPLY_MAX_BYTES = 256 << 10  # and in size: parsing (~1 s per 70 kB) cannot be interrupted
MAX_SCENES_LISTED = 200


@dataclass(frozen=True)
class Session:
    """The scene on screen and its objective; ``serial`` changes when another scene opens, so
    work started on the old one (an Apply, an upload) is dropped instead of applied to the new."""

    scene: Scene
    objective: Objective | JointObjective
    theta0: np.ndarray
    serial: int
    active: int = 0  # the view on screen in a multi-view scene

    @property
    def shown(self) -> Scene:
        """The view on screen as a one-view scene: its camera, photo and likelihoods."""
        return self.scene.view(self.active) if self.scene.others else self.scene

    @property
    def shown_objective(self) -> Objective:
        """The shown view's own objective (its energy function scores the overlay's views)."""
        obj = self.objective
        return obj.parts[self.active] if isinstance(obj, JointObjective) else obj

    def same_state(self, other: Session) -> bool:
        """The same scene state, whichever view is shown (switching photos is not a change a
        running fit must stop for)."""
        return other.scene is self.scene and other.objective is self.objective

    def with_shown(self, view: Scene) -> Scene:
        """The scene with the shown view replaced (new photo, likelihoods or camera)."""
        return self.scene.with_view(self.active, view) if self.scene.others else view


def _found_under(root: Path, patterns: tuple[str, ...], limit: int) -> list[tuple[Path, Path]]:
    """(as found, resolved) for files matching ``patterns`` below ``root``, resolved inside it
    (no symlink out, no loop), at most ``limit``."""
    root = root.resolve()
    out: list[tuple[Path, Path]] = []
    for pattern in patterns:
        for p in sorted(root.glob(pattern)):
            try:
                r = p.resolve()
            except (OSError, RuntimeError):  # a symlink loop
                continue
            if len(out) < limit and r.is_relative_to(root) and r not in (x for _, x in out):
                out.append((p, r))
    return out


def scenes_available(root: Path | None = None) -> dict[str, Path]:
    """The scenes the page may open: name → scene file. The shipped datasets, then every
    ``scene.toml`` one or two folders below ``root`` (resolved inside it: no symlink out)."""
    found = {p.parent.name: p for p in sorted(DATASETS.glob("*/scene.toml"))}
    if root is not None:
        for p, r in _found_under(root, ("*/scene.toml", "*/*/scene.toml"), MAX_SCENES_LISTED):
            if len(found) < MAX_SCENES_LISTED and r not in found.values():
                found.setdefault(printable(str(p.parent.relative_to(root.resolve()))), r)
    return found


def classifiers_available(root: Path) -> dict[str, Path]:
    """Stored classifiers (``workbench classify --save``) the page may apply: name (the path
    under ``root``) → file. Only files already under the root, never an upload: a classifier
    file is a pickle, and unpickling runs code."""
    pats = ("*.joblib", "*/*.joblib", "*/*/*.joblib")
    # a name the page can show and send back (a file name's undecodable bytes as \udce9)
    return {printable(str(p.relative_to(root.resolve()))): r for p, r in _found_under(root, pats, MAX_SCENES_LISTED)}


class Workbench:
    """State and actions of one workbench server (shared by every browser tab)."""

    def __init__(self, scene_path: str | Path, *, host: str = "127.0.0.1", port: int = 8080,
                 root: str | Path | None = None, allow_origins: tuple[str, ...] = ()) -> None:  # fmt: skip
        self.access = Access.for_host(host, allow_origins)
        scene_file(scene_path)  # a typo is an error before any server starts, not after
        if root is not None and not Path(root).is_dir():
            what = "the root is not a folder" if Path(root).exists() else "the root folder does not exist"
            raise PSMLError(what, file=str(root), hint="give --root a folder that exists (Save and Export write there)")
        check_bindable(host, port)  # viser would hang on an address it cannot bind
        with guarded_server(self.access):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port and self.server.get_port() != port:  # taken since the check: viser moved on silently
            got = self.server.get_port()
            self.server.stop()
            raise OSError(f"port {port} is in use (viser would have moved to {got}); stop the other server "
                          "or choose --port")  # fmt: skip
        self.server.scene.set_up_direction("+y")
        # No shadow maps: a label model has nothing to gain from them, and without a GPU the page
        # idles on ~20 % less CPU (the same picture; measured in Chromium, README "Fit" tab).
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        limit_uploads(self.server)
        encodable_messages(self.server)
        self.root = Path(root or Path.cwd()).resolve()
        self.out_dir = self.root / "workbench-out"
        self.lock = threading.RLock()
        self._ui_lock = threading.Lock()  # one rebuild of the page's widgets at a time
        self._apply_cancel: threading.Event | None = None  # of the newest Apply posted, till it ends
        self.view_mode = "labels"
        self.renders_done = 0
        self.last_energy: float | None = None
        self.model: Model | None = None
        self.label_map: np.ndarray | None = None
        self.guide: LearnedGuide | None = None  # a stored classifier's learned guided stage (replaced whole)
        self.current_view: np.ndarray | None = None  # the overlay drawn last (by the image worker)
        self.photo_depth = 1.0
        self.panels: Panels | None = None
        self.scenes = scenes_available(self.root)
        start = Path(scene_path).resolve()
        start = start / "scene.toml" if start.is_dir() else start
        name = next((k for k, v in self.scenes.items() if v == start), printable(start.parent.name))
        if self.scenes.get(name) != start:  # a scene from elsewhere, perhaps named like a shipped one
            name = name if name not in self.scenes else printable(f"{name} ({start.parent})")
            self.scenes = {name: start, **self.scenes}
        self.nodes = ModelNodes(self.server)
        self.frusta = ViewFrusta(self.server)
        self.fitter = Fitter(self)
        self.files = Files(self)
        self._renderer = Newest(self._render_safely, "workbench-render")
        # the overlay is drawn after the energy, by a worker of its own: a learned guided view
        # takes about a second, which a slider drag must not wait for
        self._imager = Newest(self._draw_safely, "workbench-image")
        self.images_idle = self._imager.idle  # set while no overlay is waiting or being drawn
        self._applier = Newest(self._apply, "workbench-apply")
        self.apply_idle = self._applier.idle  # set while no Apply is waiting or running
        self.state: Session | None = None
        self.brush = Brush(self)
        try:
            self.open_scene(name)
        except BaseException:
            self.close()  # a scene that does not load must not leave the port held
            raise

    # -- the session ----------------------------------------------------------------------------
    @property
    def scene(self) -> Scene:
        return self.state.scene

    @property
    def objective(self) -> Objective:
        return self.state.objective

    @property
    def theta0(self) -> np.ndarray:
        return self.state.theta0

    # what the fit keeps (the tests and the page read these)
    history = property(lambda self: self.fitter.history)
    last_fit = property(lambda self: self.fitter.last)
    fit_thread = property(lambda self: self.fitter.thread)

    def _commit(self, scene: Scene, serial: int, theta0: np.ndarray | None = None) -> bool:
        """Make ``scene`` current (with a fresh objective on the same GL context) unless another
        scene was opened since ``serial``; call with ``lock`` held."""
        old = self.state
        if old.serial != serial:
            return False
        theta0 = old.theta0 if theta0 is None else theta0
        self.state = Session(scene, objective_for(scene, old.objective.renderer), theta0, serial, old.active)
        self.fitter.session_changed()  # a fit on the old objective stops and publishes no more
        return True

    def open_scene(self, name: str) -> None:
        """Open one of the offered scenes by name (names only: the page never gives a path)."""
        if name not in self.scenes:
            raise InputError("no such scene is offered here")
        self._open(name, self.scenes[name])

    def open_folder(self, text: str) -> str:
        """Open the scene in a folder under the served root (``scene.toml`` in it); it joins the
        scene list. Returns its name there."""
        folder = inside(self.root, text, "scene folder")
        path = folder / "scene.toml" if folder.is_dir() else folder
        if path.name != "scene.toml" or not path.is_file():
            raise InputError(f"`{shown(text)}` holds no scene.toml (a scene folder has one)")
        name = next((k for k, v in self.scenes.items() if v == path), printable(str(path.parent.relative_to(self.root))))
        self._open(name, path)
        return name

    def _open(self, name: str, path: Path) -> None:
        self.fitter.stop()
        self.fitter.join()
        with self._ui_lock:  # two Open clicks at once would build two sets of widgets
            scene = load_scene(path)
            with self.lock:
                old = self.state
                renderer = old.objective.renderer if old else None  # one GL context for the server
                self.state = Session(scene, objective_for(scene, renderer), scene.parameters.values,
                                     old.serial + 1 if old else 0)  # fmt: skip
                self.fitter.history, self.fitter.last, self.fitter.seconds = (), None, 0.0
                self.fitter.session_changed()  # a Run clicked while the scene loaded
                self.model = self.label_map = self.last_energy = self.guide = None
                self.camera0 = scene.camera  # Reset returns to them after a fitted view
                self.cameras0 = tuple(v.camera for v in scene.views)
                self.theta = self.theta0.copy()
                self.source = scene.grammar.source
                self.scenes.setdefault(name, path)
                self.brush.reset(self.state.serial, scene.image.shape[:2])
            model0 = scene.grammar.derive()
            self.photo_depth = photo_depth(scene.camera, model0)
            if self.panels is None:
                self.panels = Panels(self, name)
            else:
                self.panels.scene_changed(name)
            place_cameras(self.server, scene)
            draw_grid(self.server, model0)
        self.rerender()

    def show_view(self, name: str) -> None:
        """Show another view of a multi-view scene: its photo, overlay and painting (strokes
        belong to one photo: the last view's are dropped, the likelihoods they made stay)."""
        with self.lock:
            st = self.state
            names = st.scene.view_names
            if name not in names:
                raise InputError(f"no view {shown(name)!r} in this scene (views: {', '.join(names)})")
            self.state = replace(st, active=names.index(name))
            self.photo_depth = photo_depth(self.state.shown.camera, self.model or st.scene.grammar.derive())
            self.brush.reset(st.serial, self.state.shown.image.shape[:2])
        self.rerender()

    def look_through(self, client: viser.ClientHandle) -> None:
        """Set this browser's camera to the shown view's camera (for painting and comparing); an
        opaque model is made see-through, or it would hide the photo behind it."""
        look_through(client, self.state.shown.camera, self.photo_depth)
        if self.panels.see_through():
            self.rerender()

    def apply_grammar(self, text: str) -> None:
        """Derive new PSML text on the Apply thread, within :data:`APPLY_LIMITS`; the last good
        model stays live meanwhile. A newer Apply cancels an older one; only the newest text
        waiting is ever applied, so clicks cannot pile up work."""
        if not isinstance(text, str) or len(text.encode("utf-8", "replace")) > APPLY_MAX_BYTES:
            self.panels.apply_done(f"the grammar text must be at most {APPLY_MAX_BYTES >> 10} KiB", ok=False)
            return
        self.panels.applying()
        cancel = threading.Event()  # made here, so an Apply the worker has taken but not begun is reached too
        with self.lock:
            older, self._apply_cancel = self._apply_cancel, cancel
        self._applier.post((text, cancel))  # a waiting one is replaced by this
        if older is not None:  # cancelled after the post, so it sees it was superseded and says nothing
            older.set()

    def cancel_apply(self) -> bool:
        """Stop the Apply that runs or waits; False if there is none."""
        dropped = self._applier.drop()
        with self.lock:
            if self._apply_cancel is None:
                return False
            self._apply_cancel.set()
            if dropped is not None and dropped[1] is self._apply_cancel:  # it will never run, so
                self._apply_cancel = None  # nor clear itself (a later Cancel then said one ran)
            return True

    def _apply(self, item: tuple[str, threading.Event]) -> None:
        text, cancel = item
        with self.lock:
            st = self.state
        try:
            self._apply_checked(text, st, cancel)
        finally:
            with self.lock:
                if self._apply_cancel is cancel:  # not a newer one's
                    self._apply_cancel = None

    def _apply_checked(self, text: str, st: Session, cancel: threading.Event) -> None:
        try:
            g = st.scene.grammar.with_source(text, limits=APPLY_LIMITS)
            g.check(cancel=cancel)
            st.scene.with_grammar(g)  # its labels must be the scene's
        except DerivationCancelled:
            if not self._applier.waiting:  # not superseded by a newer Apply, which reports itself
                self.panels.apply_done("cancelled; the last good model is kept", ok=False)
            return
        except PSMLError as e:
            msg = e.format(width=PANEL_QUOTE)
            if e.file == st.scene.grammar.file:  # the file's name, but the editor's text and lines
                msg += f"\n(in the editor's text: {Path(e.file).name} on disk is unchanged until Save grammar)"
            self.panels.apply_done(msg, ok=False)
            return
        except Exception as e:  # a bug must not kill the thread silently
            self.panels.apply_done(f"internal error: {type(e).__name__}: {e}", ok=False)
            return
        with self.lock:
            if cancel.is_set():
                return
            changed = g.parameters.names != self.state.objective.params.names
            # the current session's scene, not the snapshot: an upload meanwhile is kept
            if not self._commit(replace(self.state.scene, grammar=g), st.serial,
                                g.parameters.values if changed else None):  # fmt: skip
                return
            if changed:  # another parameter vector: the history's θs no longer apply
                self.theta = self.theta0.copy()
                self.fitter.history, self.fitter.last = (), None
            self.source = g.source
        with self._ui_lock:
            self.panels.apply_done("Applied.", ok=True, sliders=changed)
        self.rerender()  # θ as of now: a slider may have moved meanwhile

    def set_image(self, image: np.ndarray, serial: int) -> bool:
        """Show (and classify scribbles on) another photograph of the scene's size; painted
        strokes belonged to the old one and are dropped. False if the scene changed since."""
        with self.lock:
            st = self.state
            if st.serial != serial or image.shape[:2] != st.shown.image.shape[:2]:
                return False
            self._commit(st.with_shown(replace(st.shown, image=image)), serial)
            self.brush.reset(serial, image.shape[:2])
        self.rerender()
        return True

    def set_camera(self, camera: Camera | Sequence[Camera], serial: int) -> bool:
        """Make ``camera`` the scene's (a fitted view; one per view in a multi-view scene);
        False if the scene changed since."""
        cameras = (camera,) if isinstance(camera, Camera) else tuple(camera)
        with self.lock:
            scene = self.state.scene
            for i, cam in enumerate(cameras[: len(scene.views)]):
                scene = scene.with_view(i, replace(scene.view(i), camera=cam))
            if not self._commit(scene, serial):
                return False
            self.photo_depth = photo_depth(self.state.shown.camera, self.model or self.scene.grammar.derive())
        self.rerender()
        return True

    def set_likelihood_layer(self, label: str, layer: np.ndarray, serial: int, image: np.ndarray | None = None) -> bool:
        """Replace one label's likelihood (probabilities in [0, 1], unblurred) in the current
        scene; False if another scene was opened since ``serial`` (or, with ``image``, another
        photo is shown)."""
        with self.lock:
            if self._stale(serial, image):
                return False
            st = self.state
            s = st.shown
            prob = s.likelihood.prob.copy()
            prob[s.labels.index(label)] = from_probabilities(layer[None], (label,), blur_sigma=s.blur_sigma).prob[0]
            self._commit(st.with_shown(s.with_likelihood(from_probabilities(prob, s.labels))), serial)
        self.rerender()
        return True

    def stored_classifiers(self) -> tuple[str, ...]:
        return tuple(classifiers_available(self.root))

    def apply_classifier(self, name: str) -> str:
        """Likelihoods of the shown photo from the stored classifier ``name`` (one of
        :func:`classifiers_available`'s, looked up again now); returns what the page shows."""
        from ..classify import photo_size_error
        from ..parse import check_labels, classifier_likelihoods, read_stored

        found = classifiers_available(self.root)
        if name not in found:
            raise InputError(f"no stored classifier `{shown(name)}` under the root (put a `.joblib` file "
                             "from `workbench classify --save` there)")  # fmt: skip
        st = self.state
        image = st.shown.image
        guide = None
        if why := photo_size_error(image.shape[1], image.shape[0]):
            raise InputError(f"`{shown(name)}`: {why}")
        try:
            stored = read_stored(found[name])
            clf, stage = stored.classifier, stored.guided
            check_labels(clf, st.scene.labels)  # before seconds of features
            f1 = clf.chain[0].features(image) if stage is not None else None  # the guided stage reads them too
            posterior = clf.predict_proba(image, features=f1) if stage is not None else None
            prob = classifier_likelihoods(clf, image, st.scene.labels, posterior)
            if stage is not None:
                guide = (stage, LearnedGuide.photo_of(stage, f1, posterior))
        except ValueError as e:
            raise InputError(f"`{shown(name)}`: {e}") from None
        if not self.set_likelihood(prob, st.serial, guide=guide, image=image):
            return "The scene changed meanwhile: nothing applied."
        said = f"Likelihoods from the stored classifier `{shown(name)}` ({type(clf).__name__})."
        if stage is None:
            return said
        if stage.applies_to(st.scene.grammar.source):
            return said + " The *guided* view shows its learned guided stage."
        return said + (f" Its learned guided stage is for {shown(stage.grammar)}, not this grammar: the *guided* "
                       "view stays the fusion.")  # fmt: skip

    def set_likelihood(self, prob: np.ndarray, serial: int, scribbles: bool = False, guide: tuple | None = None,
                       image: np.ndarray | None = None) -> bool:  # fmt: skip
        """Score against new probabilities (L, H, W) from now on; False if the scene changed
        (or, with ``image``, the photo shown is no longer that one: another view, an upload).
        ``scribbles``: they come from the strokes painted in the page (which stay); ``guide``:
        (learned guided stage, its :meth:`LearnedGuide.photo_of`) of a stored classifier."""
        with self.lock:
            if self._stale(serial, image):
                return False
            st = self.state
            s = st.shown
            lik = from_probabilities(prob, s.labels, blur_sigma=s.blur_sigma)
            self._commit(st.with_shown(s.with_likelihood(lik)), serial)
            # holds while these likelihoods do (LearnedGuide.holds_for); other ones let it go
            self.guide = LearnedGuide(lik, *guide) if guide is not None else None
            if not scribbles:
                self.brush.reset(serial, s.image.shape[:2])
        self.rerender()
        return True

    def _stale(self, serial: int, image: np.ndarray | None) -> bool:
        """Work begun for scene ``serial`` (and, given, the photo ``image``) that the state on
        screen has moved past: another scene, or another photo shown (a view switch, an upload)."""
        return self.state.serial != serial or (image is not None and self.state.shown.image is not image)

    def restore_likelihood(self, likelihood, guide, serial: int, image: np.ndarray) -> bool:
        """Score against ``likelihood`` again (with its learned ``guide``): the shown photo's own
        from before its strokes trained a classifier; False if the scene or photo changed."""
        with self.lock:
            if self._stale(serial, image):
                return False
            st = self.state
            self._commit(st.with_shown(st.shown.with_likelihood(likelihood)), serial)
            self.guide = guide
        self.rerender()
        return True

    # -- the render worker ----------------------------------------------------------------------
    def request(self, theta: np.ndarray) -> None:
        """Ask for a render of θ; only the latest request is ever rendered."""
        theta = np.array(theta, float)
        with self.lock:
            if theta.shape != self.theta.shape:  # read before a session with another number of parameters
                return
            self.theta = theta
            self._renderer.post(theta.copy())

    def rerender(self) -> None:
        """Render the θ requested last again (the scene, view or overlay changed, not θ): read
        under the lock, so it cannot undo a slider move that came in meanwhile."""
        with self.lock:
            self._renderer.post(self.theta.copy())

    def _render_safely(self, theta: np.ndarray) -> None:
        try:
            self.refresh(theta)
        except Exception as e:  # keep the worker alive; show what went wrong
            self.panels.show_error(f"render failed: {e}")

    def refresh(self, theta: np.ndarray) -> None:
        """Derive, render, score θ and publish it to every client."""
        with self.lock:
            if theta.shape != self.theta.shape:  # posted for a session since replaced, whose θ is on its way
                return
            st = self.state
        obj = st.objective
        t0 = time.perf_counter()
        model = obj.model(theta)
        found = shots(st.scene, obj, theta, model)  # every view's label map and energy
        rep = combined([f.report for f in found])
        ms = (time.perf_counter() - t0) * 1e3
        with self.lock:
            if self.state is not st:  # a newer session asked for its own render
                return
            lm = found[st.active].label_map
            self.model, self.label_map, self.last_energy = model, lm, rep.total
            self.renders_done += 1
        pooled = np.concatenate([f.label_map.ravel() for f in found]) if st.scene.others else lm
        per_view = {f.name: f.report.total for f in found} if st.scene.others else None
        with self.server.atomic():
            self.nodes.draw(model, st.scene.labels, obj.label_ids, self.panels.show_void, self.panels.model_opacity)
            self.panels.show_energy(rep, ms, st.objective.params.as_dict(theta), pooled, per_view)
        self._imager.post(st)

    def _draw_safely(self, st: Session) -> None:
        try:
            self.draw_view(st)
        except Exception as e:  # keep the worker alive; show what went wrong
            self.panels.show_error(f"drawing the view failed: {e}")

    def draw_view(self, st: Session) -> None:
        """Draw the overlay of the newest render of session ``st``; nothing when a newer render or
        session has come meanwhile (it posts its own)."""
        with self.lock:
            if self.state is not st:
                return
            lm = self.label_map
        img = self.view_image(st, lm)
        with self.lock:
            if self.state is not st or self.label_map is not lm:
                return
        with self.server.atomic():
            self._draw_images(st, img)

    # -- drawing --------------------------------------------------------------------------------
    def view_image(self, st: Session | None = None, label_map: np.ndarray | None = None) -> np.ndarray:
        """The image the overlay shows now: labels, one label's mask, the per-pixel cost, the
        classifier's argmax or uncertainty, the guided or instances labels; with the painted
        strokes on top."""
        st = st or self.state
        lm = self.label_map if label_map is None else label_map
        img = view_image(st.shown, st.shown_objective.energy_fn, lm, self.view_mode, self.guide)
        return self.brush.decorate(img, st.scene.labels)

    def _draw_images(self, st: Session, img: np.ndarray) -> None:
        self.current_view = img
        draw_frustum(self.server, st.shown.camera, img, self.photo_depth)
        self.frusta.draw(st.scene, st.active, self.photo_depth)
        self.panels.show_image(img)

    # -- fitting (the page's Fit tab) -----------------------------------------------------------
    def fit_request(self) -> FitRequest:
        method, settings = self.panels.fit_settings()
        return FitRequest(method, settings, self.panels.fixed(), self.panels.fit_view)

    def step(self) -> float:
        """One iteration of the selected method from the current θ; returns the new energy."""
        return self.fitter.step(self.fit_request())

    def run(self) -> None:
        """Fit with the selected method and settings from the current θ, in a thread: the same
        :func:`~workbench.fit.fit` as ``workbench fit``, so the same θ."""
        self.fitter.run(self.fit_request())

    def stop(self) -> None:
        self.fitter.stop()

    def reset(self) -> None:
        self.fitter.reset()

    def set_from_slider(self, theta: np.ndarray) -> None:
        self.fitter.forget_stepper()
        self.request(theta)

    # -- files ----------------------------------------------------------------------------------
    def save(self, folder: str | None = None) -> Path:
        return self.files.save(folder)

    def export(self, folder: str | None = None) -> Path:
        return self.files.export(folder)

    def close(self) -> None:
        """Stop the threads (nothing is drawn after this), then the server."""
        self.stop()
        self.cancel_apply()
        self.brush.close()
        self._renderer.close()
        self._imager.close()
        self._applier.close()
        self.fitter.join()
        self.server.stop()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
        query = f"/?token={self.access.token}" if self.access.token else ""
        return f"http://{shown}:{self.server.get_port()}{query}"


def serve(scene: str | Path | None = None, *, host: str = "127.0.0.1", port: int = 8080, block: bool = True,
          root: str | Path | None = None, allow_origins: tuple[str, ...] = ()) -> Workbench:  # fmt: skip
    """Open the workbench on ``scene`` (default: datasets/three_blocks)."""
    wb = Workbench(scene or DATASETS / "three_blocks", host=host, port=port, root=root, allow_origins=allow_origins)
    if block:
        if wb.access.token:
            print(f"warning: serving on {host}, not this machine only: anyone who can reach port "
                  f"{wb.server.get_port()} and has the token below can run grammars and write files under "
                  f"{wb.root}", flush=True)  # fmt: skip
        if wb.access.token and host in ("0.0.0.0", "::"):
            import socket

            print(f"from another machine: http://{socket.gethostname()}:{wb.server.get_port()}/?token={wb.access.token}",
                  flush=True)  # fmt: skip
        print(f"workbench: {wb.url}  (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            wb.close()
    return wb


__all__ = ["Session", "Workbench", "scenes_available", "serve"]
