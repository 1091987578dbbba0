"""The browser workbench: model, camera frustum and overlay in 3D; θg sliders; fitting; grammar
editing; scenes. A thin layer over the Python API the CLI uses.

Threads: GUI callbacks only validate and post; one render worker derives, renders and scores the
latest θ (stale requests are dropped); Apply and Run have a thread each. What they share is one
:class:`Session` (scene + objective), replaced whole under ``lock``: every change (a new grammar,
an upload, another scene) is built from the session current at commit time, so none is lost.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import viser

from ..fit import FitResult, fit, objective_for, write_fit
from ..likelihood import from_probabilities
from ..model import Model
from ..objective import Objective
from ..optimize import Iteration, make_optimizer
from ..psml import DerivationCancelled, Limits, PSMLError, write_properties
from ..scene import Scene, load_scene
from .drawing import draw_frustum, draw_model, place_cameras, view_image
from .guard import Access, check_bindable, guarded_server
from .inputs import InputError, fenced, inside, limit_uploads
from .panels import Panels

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
APPLY_LIMITS = Limits(max_seconds=10.0)  # grammar text from the page: bounded in time too
APPLY_MAX_BYTES = 256 << 10  # and in size: parsing (~1 s per 70 kB) cannot be interrupted


@dataclass(frozen=True)
class Session:
    """The scene on screen and its objective; ``serial`` changes when another scene opens, so
    work started on the old one (an Apply, an upload) is dropped instead of applied to the new."""

    scene: Scene
    objective: Objective
    theta0: np.ndarray
    serial: int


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

    def drop(self) -> None:
        """Forget the item waiting (not the one running)."""
        with self._lock:
            self._item = None
        self._wake.set()  # so that ``idle`` is set again if nothing runs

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


def scenes_available() -> dict[str, Path]:
    """The scenes the page may open: name → scene file (the shipped datasets)."""
    return {p.parent.name: p for p in sorted(DATASETS.glob("*/scene.toml"))}


class Workbench:
    """State and actions of one workbench server (shared by every browser tab)."""

    def __init__(self, scene_path: str | Path, *, host: str = "127.0.0.1", port: int = 8080,
                 root: str | Path | None = None, allow_origins: tuple[str, ...] = ()) -> None:  # fmt: skip
        self.access = Access.for_host(host, allow_origins)
        check_bindable(host, port)  # viser would hang on an address it cannot bind
        with guarded_server(self.access):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port and self.server.get_port() != port:  # taken since the check: viser moved on silently
            got = self.server.get_port()
            self.server.stop()
            raise OSError(f"port {port} is in use (viser would have moved to {got}); stop the other server "
                          "or choose --port")  # fmt: skip
        self.server.scene.set_up_direction("+y")
        limit_uploads(self.server)
        self.root = Path(root or Path.cwd()).resolve()
        self.out_dir = self.root / "workbench-out"
        self.lock = threading.RLock()
        self._stop_fit = threading.Event()
        self._ui_lock = threading.Lock()  # one rebuild of the page's widgets at a time
        self._apply_cancel: threading.Event | None = None  # of the Apply running now
        self.fit_thread: threading.Thread | None = None
        self.last_fit: FitResult | None = None
        self.history: list[tuple[int, float]] = []
        self.view_mode = "labels"
        self.renders_done = 0
        self.last_energy: float | None = None
        self.model: Model | None = None
        self.label_map: np.ndarray | None = None
        self._stepper = None
        self.scenes = scenes_available()
        start = Path(scene_path).resolve()
        start = start / "scene.toml" if start.is_dir() else start
        name = next((k for k, v in self.scenes.items() if v == start), start.parent.name)
        if self.scenes.get(name) != start:  # a scene from elsewhere, perhaps named like a shipped one
            name = name if name not in self.scenes else f"{name} ({start.parent})"
            self.scenes = {name: start, **self.scenes}
        self._renderer = Newest(self._render_safely, "workbench-render")
        self._applier = Newest(self._apply, "workbench-apply")
        self.apply_idle = self._applier.idle  # set while no Apply is waiting or running
        self.state: Session | None = None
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

    def _commit(self, scene: Scene, serial: int, theta0: np.ndarray | None = None) -> bool:
        """Make ``scene`` current (with a fresh objective on the same GL context) unless another
        scene was opened since ``serial``; call with ``lock`` held."""
        old = self.state
        if old.serial != serial:
            return False
        theta0 = old.theta0 if theta0 is None else theta0
        self.state = Session(scene, objective_for(scene, old.objective.renderer), theta0, serial)
        self._stepper = None
        return True

    def open_scene(self, name: str) -> None:
        """Open one of the offered scenes by name (names only: the page never gives a path)."""
        if name not in self.scenes:
            raise InputError("no such scene is offered here")
        with self._ui_lock:  # two Open clicks at once would build two sets of widgets
            scene = load_scene(self.scenes[name])
            with self.lock:
                old = self.state
                renderer = old.objective.renderer if old else None  # one GL context for the server
                self.state = Session(scene, objective_for(scene, renderer), scene.parameters.values,
                                     old.serial + 1 if old else 0)  # fmt: skip
                self._stepper = None
                self.theta = self.theta0.copy()
                self.history = []
                self.source = scene.grammar.source
            self.panels = Panels(self, tuple(self.scenes), name)
            self._draw_static()
        self.request(self.theta)

    def apply_grammar(self, text: str) -> None:
        """Derive new PSML text on the Apply thread, within :data:`APPLY_LIMITS`; the last good
        model stays live meanwhile. A newer Apply cancels an older one; only the newest text
        waiting is ever applied, so clicks cannot pile up work."""
        if not isinstance(text, str) or len(text.encode("utf-8", "replace")) > APPLY_MAX_BYTES:
            self.panels.apply_done(f"the grammar text must be at most {APPLY_MAX_BYTES >> 10} KiB", ok=False)
            return
        self.cancel_apply()  # the one running now, if any; a waiting one is replaced by this
        self.panels.applying()
        self._applier.post(text)

    def cancel_apply(self) -> None:
        self._applier.drop()
        with self.lock:
            if self._apply_cancel is not None:
                self._apply_cancel.set()

    def _apply(self, text: str) -> None:
        cancel = threading.Event()
        with self.lock:
            self._apply_cancel, st = cancel, self.state
        try:
            self._apply_checked(text, st, cancel)
        finally:
            with self.lock:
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
            self.panels.apply_done(str(e), ok=False)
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
            if changed:
                self.theta = self.theta0.copy()
            self.source = g.source
            theta = self.theta
        with self._ui_lock:
            self.panels.apply_done("Applied.", ok=True, sliders=changed)
        self.request(theta)

    def set_image(self, image: np.ndarray) -> None:
        """Show (and classify scribbles on) another photograph of the scene's size."""
        with self.lock:
            st = self.state
            self._commit(replace(st.scene, image=image), st.serial)
        self.request(self.theta)

    def set_likelihood_layer(self, label: str, layer: np.ndarray, serial: int) -> bool:
        """Replace one label's likelihood (probabilities in [0, 1], unblurred) in the current
        scene; False if another scene was opened since ``serial``."""
        with self.lock:
            if self.state.serial != serial:
                return False
            s = self.state.scene
            prob = s.likelihood.prob.copy()
            prob[s.labels.index(label)] = from_probabilities(layer[None], (label,), blur_sigma=s.blur_sigma).prob[0]
            self._commit(s.with_likelihood(from_probabilities(prob, s.labels)), serial)
        self.request(self.theta)
        return True

    def set_likelihood(self, prob: np.ndarray, serial: int) -> bool:
        """Score against new probabilities (L, H, W) from now on; False if the scene changed."""
        with self.lock:
            if self.state.serial != serial:
                return False
            s = self.state.scene
            self._commit(s.with_likelihood(from_probabilities(prob, s.labels, blur_sigma=s.blur_sigma)), serial)
        self.request(self.theta)
        return True

    # -- the render worker ----------------------------------------------------------------------
    def request(self, theta: np.ndarray) -> None:
        """Ask for a render of θ; only the latest request is ever rendered."""
        with self.lock:
            self.theta = np.array(theta, float)
            self._renderer.post(self.theta.copy())

    def _render_safely(self, theta: np.ndarray) -> None:
        try:
            self.refresh(theta)
        except Exception as e:  # keep the worker alive; show what went wrong
            self.panels.show_error(f"render failed: {e}")

    def refresh(self, theta: np.ndarray) -> None:
        """Derive, render, score θ and publish it to every client."""
        with self.lock:
            st = self.state
        obj = st.objective
        t0 = time.perf_counter()
        model = obj.model(theta)
        lm = obj.label_map(theta, model)
        rep = obj.energy_fn.report(lm)
        ms = (time.perf_counter() - t0) * 1e3
        with self.lock:
            if self.state is not st:  # a newer session asked for its own render
                return
            self.model, self.label_map, self.last_energy = model, lm, rep.total
            self.renders_done += 1
        with self.server.atomic():
            draw_model(self.server, model, st.scene.labels, st.objective.label_ids, self.panels.show_void)
            self._draw_images(st)
            self.panels.show_energy(rep, ms)

    # -- drawing --------------------------------------------------------------------------------
    def _draw_static(self) -> None:
        self.frustum_scale = place_cameras(self.server, self.scene)

    def view_image(self, st: Session | None = None) -> np.ndarray:
        """The image the overlay shows now: labels, one label's mask, or the per-pixel cost."""
        st = st or self.state
        return view_image(st.scene, st.objective.energy_fn, self.label_map, self.view_mode)

    def _draw_images(self, st: Session) -> None:
        self.current_view = img = self.view_image(st)
        draw_frustum(self.server, st.scene.camera, img, self.frustum_scale)
        self.panels.show_image(img)

    # -- fitting --------------------------------------------------------------------------------
    def step(self) -> float:
        """One iteration of the selected method from the current θ; returns the new energy."""
        method, settings = self.panels.fit_settings()
        with self.lock:
            st = self.state
            if self._stepper is None:
                obj = objective_for(st.scene, st.objective.renderer)
                self._stepper = (obj, make_optimizer(method, **settings).iterate(obj, self.theta))
                first = next(self._stepper[1])
                if not self.history:
                    self.history.append((0, first.energy * obj.npix))
            obj, stepper = self._stepper
            try:
                it = next(stepper)
            except StopIteration:
                self._stepper = None
                return float(self.last_energy or 0.0)
            self.history.append((len(self.history), it.energy * obj.npix))
        self._publish_theta(it.theta)
        return it.energy * obj.npix

    def run(self) -> None:
        """Fit with the selected method and settings from the current θ, in a thread: the same
        :func:`~workbench.fit.fit` as ``workbench fit``, so the same θ."""
        method, settings = self.panels.fit_settings()
        with self.lock:  # a double click starts one fit
            if self.fit_thread is not None and self.fit_thread.is_alive():
                return
            st, theta = self.state, self.theta.copy()
            self._stop_fit.clear()
            self.fit_thread = threading.Thread(target=self._run, args=(st, theta, method, settings),
                                               name="workbench-fit", daemon=True)  # fmt: skip
            self.fit_thread.start()

    def _run(self, st: Session, theta: np.ndarray, method: str, settings: dict) -> None:
        obj = objective_for(st.scene, st.objective.renderer)  # its own counters and cache
        self.panels.progress(0.0, running=True)
        total = settings.get("max_iter", 200) if method == "gd" else None

        def on_iteration(it: Iteration) -> None:
            with self.lock:
                self.history.append((len(self.history), it.energy * obj.npix))
            if self.state.serial == st.serial:
                self._publish_theta(it.theta)
            if total:
                self.panels.progress(min(99.0, 100.0 * it.index / total), running=True)

        try:
            res = fit(st.scene, method, theta0=theta, objective=obj, on_iteration=on_iteration,
                      should_stop=self._stop_fit.is_set, **settings)  # fmt: skip
        except Exception as e:
            self.panels.show_fit_message(f"fit failed:\n{fenced(str(e))}")
            self.panels.progress(0.0, running=False)
            return
        self.last_fit = res
        if self.state.serial == st.serial:
            self._publish_theta(res.theta)
        self.panels.progress(100.0, running=False)

    def stop(self) -> None:
        self._stop_fit.set()

    def reset(self) -> None:
        self.stop()
        if self.fit_thread is not None:
            self.fit_thread.join(timeout=30)
        with self.lock:
            self.history = []
            self._stepper = None
            theta0 = self.theta0
        self._publish_theta(theta0)

    def _publish_theta(self, theta: np.ndarray) -> None:
        self.panels.set_slider_values(theta)
        self.panels.show_history(self.history)
        self.request(theta)

    def set_from_slider(self, theta: np.ndarray) -> None:
        with self.lock:
            self._stepper = None
        self.request(theta)

    def output_folder(self, text: str) -> Path:
        """The page's output folder, which must lie inside :attr:`root`."""
        self.out_dir = inside(self.root, text, "output folder")
        return self.out_dir

    def save(self, folder: str | None = None) -> Path:
        out = self.output_folder(folder) if folder is not None else self.out_dir
        with self.lock:
            st, theta = self.state, self.theta.copy()
        path = out / "params.properties"
        write_properties(path, st.objective.params.with_values(theta),
                         header=f"saved from the workbench: {st.scene.path}")  # fmt: skip
        return path

    def export(self, folder: str | None = None) -> Path:
        """Every file ``workbench fit`` writes, for the θ on screen."""
        out = self.output_folder(folder) if folder is not None else self.out_dir
        with self.lock:
            st, theta = self.state, self.theta.copy()
        obj, res = st.objective, self.last_fit
        if res is None or not np.array_equal(res.theta, theta):  # θ set by hand since
            its = self._history_iterations(st, theta)
            res = FitResult("manual", st.theta0, theta, obj.report(theta).total, obj.report(st.theta0).total, its)
        write_fit(st.scene, obj, res, out, command=f"the browser workbench ({res.method})")
        return out

    def _history_iterations(self, st: Session, theta: np.ndarray) -> list[Iteration]:
        npix = st.objective.npix
        its = [Iteration(i, st.theta0, e / npix, 0, 0) for i, e in self.history[:-1]]
        e_now = (self.last_energy or 0.0) / npix
        return [*its, Iteration(len(its), theta, e_now, 0, 0)]

    def close(self) -> None:
        """Stop the threads (nothing is drawn after this), then the server."""
        self.stop()
        self.cancel_apply()
        self._renderer.close()
        self._applier.close()
        if self.fit_thread is not None and self.fit_thread is not threading.current_thread():
            self.fit_thread.join(timeout=30)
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
