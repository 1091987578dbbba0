"""The browser workbench: model, camera frustum and overlay in 3D; θg sliders; fitting; grammar
editing; scenes. GUI callbacks only post requests; one worker thread derives, renders and scores
the latest θ (stale slider values are dropped), and one lock guards the shared state.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import viser
import viser.transforms as vtf

from ..fit import FitResult, objective_for, write_fit
from ..geometry import export, terminal_triangles
from ..model import Model
from ..optimize import METHODS, make_optimizer
from ..overlay import colorize, heat, mask_overlay, overlay
from ..palette import label_colors
from ..psml import Grammar, PSMLError, write_properties
from ..scene import load_scene
from .panels import build_panels

DATASETS = Path(__file__).resolve().parents[2] / "datasets"


class Workbench:
    """State and actions of one workbench server (shared by every browser tab)."""

    def __init__(self, scene_path: str | Path, *, host: str = "127.0.0.1", port: int = 8080,
                 out_dir: str | Path = "workbench-out") -> None:  # fmt: skip
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+y")
        self.out_dir = Path(out_dir)
        self.lock = threading.RLock()
        self._wake = threading.Event()
        self._request: np.ndarray | None = None
        self._closing = False
        self._stop_fit = threading.Event()
        self.fit_thread: threading.Thread | None = None
        self.history: list[tuple[int, float]] = []
        self.view_mode = "labels"
        self.renders_done = 0
        self.last_energy: float | None = None
        self.model: Model | None = None
        self.label_map: np.ndarray | None = None
        self._stepper = None
        self.open_scene(scene_path)
        self._worker = threading.Thread(target=self._work, name="workbench-render", daemon=True)
        self._worker.start()

    # -- scene and grammar ----------------------------------------------------------------------
    def open_scene(self, path: str | Path) -> None:
        scene = load_scene(path)
        with self.lock:
            old = getattr(self, "objective", None)
            self.scene = scene
            self.objective = objective_for(scene, old.renderer if old else None)  # one GL context
            self.theta0 = scene.parameters.values
            self.theta = self.theta0.copy()
            self.history = []
            self._stepper = None
            self.source = scene.grammar.source
        self.panels = build_panels(self)
        self._draw_static()
        self.request(self.theta)

    def apply_grammar(self, text: str) -> str | None:
        """Rebuild from new PSML text; on error keep the last good model and return the message."""
        s = self.scene
        try:
            g = Grammar(text, s.grammar.file, properties=s.grammar.overlay)
            ps = g.parameters
            model = g.derive()
            missing = [lab for lab in model.labels if lab not in s.labels]
            if missing:
                raise PSMLError(f"label(s) {', '.join(missing)} have no likelihood image in this "
                                "scene", file=s.grammar.file)  # fmt: skip
        except PSMLError as e:
            return str(e)
        with self.lock:
            changed = ps.names != self.objective.params.names
            s.grammar = g
            self.objective = objective_for(s, self.objective.renderer)
            self.source = text
            if changed:
                self.theta0 = ps.values
                self.theta = ps.values.copy()
            self._stepper = None
        if changed:
            self.panels.rebuild_sliders()
        self.request(self.theta)
        return None

    def set_image(self, image: np.ndarray) -> None:
        """Show (and classify scribbles on) another photograph of the scene's size."""
        from dataclasses import replace

        with self.lock:
            self.scene = replace(self.scene, image=image)
        self.request(self.theta)

    def set_likelihood(self, likelihood) -> None:
        """Score against new likelihoods (same labels and size) from now on, and redraw."""
        with self.lock:
            self.scene = self.scene.with_likelihood(likelihood)
            self.objective = objective_for(self.scene, self.objective.renderer)  # one GL context
            self._stepper = None
        self.request(self.theta)

    # -- the render worker ----------------------------------------------------------------------
    def request(self, theta: np.ndarray) -> None:
        """Ask for a render of θ; only the latest request is ever rendered."""
        with self.lock:
            self._request = np.array(theta, float)
        self._wake.set()

    def _work(self) -> None:
        while not self._closing:
            self._wake.wait()
            self._wake.clear()
            with self.lock:
                theta, self._request = self._request, None
            if theta is None:
                continue
            try:
                self.refresh(theta)
            except Exception as e:  # keep the worker alive; show what went wrong
                self.panels.show_error(f"render failed: {e}")

    def refresh(self, theta: np.ndarray) -> None:
        """Derive, render, score θ and publish it to every client."""
        with self.lock:
            obj = self.objective
            t0 = time.perf_counter()
            model = obj.model(theta)
            lm = obj.label_map(theta, model)
            rep = obj.report(theta)
            self.theta, self.model, self.label_map = np.array(theta, float), model, lm
            self.last_energy = rep.total
            self.renders_done += 1
            ms = (time.perf_counter() - t0) * 1e3
        with self.server.atomic():
            self._draw_model(model)
            self._draw_images()
            self.panels.show_energy(rep, ms)

    # -- drawing --------------------------------------------------------------------------------
    def _draw_static(self) -> None:
        cam = self.scene.camera
        bounds = self.scene.grammar.derive().bounds()
        centre = bounds.mean(0)
        self.server.initial_camera.position = tuple(cam.eye + (cam.eye - centre) * 0.6 +
                                                    np.array([0, 0.3, 0]) * np.linalg.norm(cam.eye - centre))  # fmt: skip
        self.server.initial_camera.look_at = tuple((centre + cam.eye) / 2)
        for client in self.server.get_clients().values():
            client.camera.position = self.server.initial_camera.position
            client.camera.look_at = self.server.initial_camera.look_at
        self.frustum_scale = float(np.linalg.norm(cam.eye - centre) * 0.35)

    def _draw_model(self, model: Model) -> None:
        colors = label_colors(self.scene.labels)
        show_void = self.panels.show_void
        # the renderer's batched arrays (boxes in one einsum), split by label id; void terminals,
        # which the renderer never sees, are meshed one by one
        all_tris, ids = model.triangles(self.objective.label_ids)
        voids = [tri for t in model.terminals if t.void and len(tri := terminal_triangles(t))]
        for k, lab in enumerate(self.scene.labels[1:], start=1):
            tris = [all_tris[ids == k]]
            name = f"/model/{lab}"
            if not len(tris[0]):
                self.server.scene.add_mesh_simple(name, np.zeros((3, 3)), np.array([[0, 1, 2]]),
                                                  visible=False)  # fmt: skip
                continue
            v = np.concatenate(tris).reshape(-1, 3).astype(np.float32)
            f = np.arange(len(v)).reshape(-1, 3)
            self.server.scene.add_mesh_simple(name, v, f, color=tuple(colors[lab]), flat_shading=True)
        if voids:
            v = np.concatenate(voids).reshape(-1, 3).astype(np.float32)
            self.server.scene.add_mesh_simple("/void", v, np.arange(len(v)).reshape(-1, 3),
                                              wireframe=True, color=(0.5, 0.5, 0.5),
                                              visible=show_void)  # fmt: skip
        else:
            self.server.scene.add_mesh_simple("/void", np.zeros((3, 3)), np.array([[0, 1, 2]]),
                                              visible=False)  # fmt: skip

    def view_image(self) -> np.ndarray:
        """The image the overlay shows now: labels, one label's mask, or the per-pixel cost."""
        s, lm = self.scene, self.label_map
        if lm is None:
            return s.image
        if self.view_mode == "cost":
            return heat(self.objective.energy_fn.cost_image(lm), vmax=7.0)
        if self.view_mode.startswith("mask: "):
            k = s.labels.index(self.view_mode[6:])
            return mask_overlay(s.image, lm == k)
        if self.view_mode == "label map":
            return colorize(lm, s.labels)
        return overlay(s.image, lm, s.labels)

    def _draw_images(self) -> None:
        img = self.view_image()
        self.current_view = img
        cam = self.scene.camera
        R = cam.pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL camera → viser's OpenCV frame
        small = img[:: max(1, cam.width // 320), :: max(1, cam.width // 320)]
        self.server.scene.add_camera_frustum(
            "/camera", fov=cam.yfov, aspect=cam.width / cam.height, scale=self.frustum_scale,
            image=small, wxyz=vtf.SO3.from_matrix(R).wxyz, position=cam.eye, color=(230, 60, 60))  # fmt: skip
        self.panels.show_image(img)

    # -- fitting --------------------------------------------------------------------------------
    def _optimizer(self):
        p = self.panels
        if p.method == "gd":
            return make_optimizer("gd", gamma=p.gamma, eps=p.eps, max_iter=p.max_iter)
        return make_optimizer(p.method)

    def step(self) -> float:
        """One iteration of the selected method from the current θ; returns the new energy."""
        with self.lock:
            if self._stepper is None:
                self._stepper = self._optimizer().iterate(self.objective, self.theta)
                first = next(self._stepper)
                if not self.history:
                    self.history.append((0, first.energy * self.objective.npix))
            try:
                it = next(self._stepper)
            except StopIteration:
                self._stepper = None
                return float(self.last_energy or 0.0)
            self.history.append((len(self.history), it.energy * self.objective.npix))
        self._publish_theta(it.theta)
        return it.energy * self.objective.npix

    def run(self) -> None:
        if self.fit_thread is not None and self.fit_thread.is_alive():
            return
        self._stop_fit.clear()
        self.fit_thread = threading.Thread(target=self._run, name="workbench-fit", daemon=True)
        self.fit_thread.start()

    def _run(self) -> None:
        opt = self._optimizer()
        with self.lock:
            theta, obj = self.theta.copy(), self.objective
        total = getattr(opt, "max_iter", 200)
        self.panels.progress(0.0, running=True)
        for it in opt.iterate(obj, theta):
            with self.lock:
                self.history.append((len(self.history), it.energy * obj.npix))
            self._publish_theta(it.theta)
            self.panels.progress(min(99.0, 100.0 * it.index / max(total, 1)), running=True)
            if self._stop_fit.is_set():
                break
        self.panels.progress(100.0, running=False)

    def stop(self) -> None:
        self._stop_fit.set()

    def reset(self) -> None:
        self.stop()
        with self.lock:
            self.history = []
            self._stepper = None
        self._publish_theta(self.theta0)

    def _publish_theta(self, theta: np.ndarray) -> None:
        self.panels.set_slider_values(theta)
        self.panels.show_history(self.history)
        self.request(theta)

    def set_from_slider(self, theta: np.ndarray) -> None:
        with self.lock:
            self._stepper = None
        self.request(theta)

    def save(self) -> Path:
        path = self.out_dir / "params.properties"
        ps = self.objective.params
        write_properties(
            path, ps.with_values(self.theta), header=f"saved from the workbench: {self.scene.path}"
        )
        return path

    def export(self) -> Path:
        obj, theta = self.objective, self.theta
        its = self._history_iterations()
        res = FitResult("workbench", self.theta0, theta, obj.report(theta).total,
                        obj.report(self.theta0).total, its, obj.evaluations, obj.renders)  # fmt: skip
        write_fit(self.scene, obj, res, self.out_dir)
        export(obj.model(theta), self.out_dir / "model.glb")
        return self.out_dir

    def _history_iterations(self):
        from ..optimize import Iteration

        npix = self.objective.npix
        its = [Iteration(i, self.theta0, e / npix, 0, 0) for i, e in self.history[:-1]]
        e_now = (self.last_energy or 0.0) / npix
        return [*its, Iteration(len(its), self.theta.copy(), e_now, 0, 0)]

    def close(self) -> None:
        self._closing = True
        self.stop()
        self._wake.set()
        self.server.stop()


def scenes_available() -> list[str]:
    return sorted(str(p.parent.relative_to(DATASETS)) for p in DATASETS.glob("*/scene.toml"))


def serve(scene: str | Path | None = None, *, host: str = "127.0.0.1", port: int = 8080,
          block: bool = True) -> Workbench:  # fmt: skip
    """Open the workbench on ``scene`` (default: datasets/three_blocks)."""
    wb = Workbench(scene or DATASETS / "three_blocks", host=host, port=port)
    if block:
        print(f"workbench: http://{host}:{port}  (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            wb.close()
    return wb


__all__ = ["METHODS", "Workbench", "scenes_available", "serve"]
