"""Fitting from the page: Step, Run, Stop, Reset and the θ history, over the API ``workbench fit``
uses. Every Step and every iteration of a Run appends (θ, E) to the history (a Run shows its
newest at most twice a second); the page's scrubber jumps back to any entry, which sets θ and
shows that entry's energy again."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from ..camera import Camera
from ..fit import VIEW_ROUNDS, FitResult, fit, objective_for
from ..optimize import Iteration, make_optimizer
from ..psml import PSMLError
from .inputs import InputError, fenced
from .page import PANEL_QUOTE

ITERATION_LIMITED = ("gd", "lbfgs")  # the methods whose iteration limit bounds the progress bar
# A Run shows its newest iteration at most this often (every one still enters the history): each
# shown θ sends meshes, two images and the plot to every page, and more than a page draws (a slow
# link, a browser without a GPU) would only queue up behind the Run.
RUN_DRAW_INTERVAL = 0.5


@dataclass(frozen=True)
class Entry:
    """One point of the history: θg, total E, the cameras it was scored with (one per view), and
    what made it."""

    theta: np.ndarray
    energy: float
    cameras: tuple[Camera, ...]
    what: str

    @property
    def camera(self) -> Camera:
        return self.cameras[0]


def cameras_at(obj, theta: np.ndarray) -> tuple[Camera, ...]:
    """Every view's camera at θ (one for a one-view objective)."""
    return tuple(obj.cameras_at(theta)) if hasattr(obj, "cameras_at") else (obj.camera_at(theta),)


@dataclass(frozen=True)
class FitRequest:
    """What the page asked for: method, its settings, the parameters held fixed, the view too."""

    method: str
    settings: dict
    fixed: frozenset[str] = frozenset()
    fit_view: bool = False


def ended(req: FitRequest, res: FitResult) -> str:
    """Why a fit ended, as a user reads it."""
    n = res.iterations
    if res.stopped:
        return f"stopped at iteration {n}"
    if req.fit_view:
        return f"finished: {n} iterations, θg alone then with the view, {VIEW_ROUNDS} rounds"
    limit = req.settings.get("max_iter")
    if req.method in ITERATION_LIMITED and limit is not None and n >= limit:
        return f"iteration limit reached ({limit})"
    return f"converged after {n} iterations" if req.method in ITERATION_LIMITED else f"finished ({n} iterations)"


def rose_note(before: float, after: float, method: str) -> str:
    """What the status adds when a Step raised E from where it started (plain gd climbs where γ
    is too large: a new user saw E go 148,150 → 156,231 → 251,773 on the facade, nothing said)."""
    if after <= before:
        return ""
    return f": E rose by {after - before:,.1f}" + (" (a smaller γ, or Run robust)" if method == "gd" else "")


def said(e: Exception) -> str:
    """An error's text for the panel: a PSML error's quote cut to fit it."""
    return e.format(width=PANEL_QUOTE) if isinstance(e, PSMLError) else str(e)


def lowest_note(res: FitResult, npix: int, positions: dict[int, int] | None = None) -> str:
    """Where a fit ended above the lowest E it passed (plain gd can climb: its step is fixed),
    which iteration that was and, from ``positions`` (iteration → its history entry; the history
    also holds the Steps and Runs before this one), where the history slider finds it. (Every
    other method's last iteration is its answer, the lowest: :func:`~workbench.fit.fit`.)"""
    energies = np.array([h.energy for h in res.history])
    if len(energies) < 2 or energies[-1] <= energies.min() * (1 + 1e-9):
        return ""
    k = int(energies.argmin())
    low, end = energies[k] * npix, energies[-1] * npix
    i = res.history[k].index
    where = f"history entry {positions[i]}" if positions and i in positions else "the history slider"
    return f"; E was lowest at iteration {i} ({low:,.1f}, against {end:,.1f} at the end): {where} goes back there"


class Fitter:
    """The fit state of one workbench (shared by its tabs); its lists are replaced, never
    mutated in place, under the app's lock."""

    def __init__(self, app) -> None:
        self.app = app
        self.history: tuple[Entry, ...] = ()
        self.thread: threading.Thread | None = None
        self.last: FitResult | None = None
        self.seconds = 0.0  # spent in Step and Run since the last Reset
        self._stop = threading.Event()
        self._stepper = None
        self._step_lock = threading.Lock()  # Step clicks arrive on several threads: one at a time

    def forget_stepper(self) -> None:
        with self.app.lock:
            self._stepper = None

    def session_changed(self) -> None:
        """The scene, grammar or likelihoods changed: a Run on the old objective stops (and
        publishes nothing more), and the next Step starts afresh."""
        self._stop.set()
        self._stepper = None

    def _append(self, st, obj, theta: np.ndarray, energy: float, what: str) -> int | None:
        """Add an entry unless the session changed since ``st`` (then the entry is not this one's,
        and None is returned); returns its position in the history."""
        entry = Entry(np.array(theta[: obj.n_model], float), float(energy), cameras_at(obj, theta), what)
        with self.app.lock:
            if not self.app.state.same_state(st):
                return None
            self.history = (*self.history, entry)
            return len(self.history) - 1

    def objective(self, st, req: FitRequest):
        return objective_for(st.scene, st.objective.renderer, fit_view=req.fit_view, fixed=req.fixed)

    def step(self, req: FitRequest) -> float:
        """One iteration of the requested method from the θ on screen; returns the new E."""
        if self.thread is not None and self.thread.is_alive():
            raise InputError("a Run is going: Stop it before stepping")
        with self._step_lock:  # Step clicks arrive on several threads: one at a time
            return self._step(req)

    def _step(self, req: FitRequest) -> float:
        t0 = time.perf_counter()
        with self.app.lock:
            st, theta, stepper = self.app.state, self.app.theta.copy(), self._stepper
        if stepper is None or stepper[0] != req or not stepper[1].same_state(st):
            obj = self.objective(st, req)
            start = np.concatenate([theta, obj.params.values[obj.n_model :]])
            it = make_optimizer(req.method, **req.settings).iterate(obj, start)
            first = next(it)  # outside the lock: a CMA-ES generation renders a whole population
            stepper = self._stepper = (req, st, obj, it, first.energy * obj.npix)
            if not self.history:
                self._append(st, obj, first.theta, first.energy * obj.npix, "start")
        _, _, obj, it, before = stepper  # E where this Step starts (not the history's last after a jump)
        try:
            step = next(it)
        except StopIteration:
            self._stepper = None
            self.app.panels.fit_status(f"{req.method}: nothing left to do (converged)")
            return float(self.app.last_energy or 0.0)
        self.seconds += time.perf_counter() - t0
        with self.app.lock:  # unless a slider move or a jump forgot it meanwhile: the next Step starts there
            if self._stepper is stepper:
                self._stepper = stepper = (*stepper[:4], step.energy * obj.npix)
        if self._append(st, obj, step.theta, step.energy * obj.npix, f"step ({req.method})") is None:
            return float(self.app.last_energy or 0.0)  # the scene changed while it ran
        self._publish(step.theta, obj)
        if obj.view is not None:  # the stepped view becomes the scene's camera (the next Step starts there)
            self.app.set_camera(cameras_at(obj, step.theta), st.serial)
        self.app.panels.fit_status(f"step {len(self.history) - 1} ({req.method})"
                                   + rose_note(before, step.energy * obj.npix, req.method))  # fmt: skip
        return step.energy * obj.npix

    def run(self, req: FitRequest) -> None:
        """Fit in a thread with :func:`~workbench.fit.fit`, as ``workbench fit`` does: same θ."""
        with self.app.lock:  # a double click starts one fit
            if self.thread is not None and self.thread.is_alive():
                return
            st, theta = self.app.state, self.app.theta.copy()
            self._stop.clear()
            self.thread = threading.Thread(target=self._run, args=(st, theta, req), name="workbench-fit", daemon=True)
            self.thread.start()

    def _run(self, st, theta: np.ndarray, req: FitRequest) -> None:
        panels = self.app.panels
        panels.running(True)  # Step greyed out: a refusal in the status line would be overwritten at once
        try:
            self._run_fit(st, theta, req, panels)
        finally:
            panels.running(False)

    def _run_fit(self, st, theta: np.ndarray, req: FitRequest, panels) -> None:
        try:
            obj = self.objective(st, req)  # its own counters and cache
        except Exception as e:
            panels.fit_status(f"fit failed:\n{fenced(said(e))}")
            return
        limit = req.settings.get("max_iter") if req.method in ITERATION_LIMITED and not req.fit_view else None
        panels.progress(0.0 if limit else 100.0, running=True)  # no known end: an animated full bar
        panels.fit_status(f"{req.method}: starting…")

        positions: dict[int, int] = {}  # iteration → its history entry, for the note on the lowest E
        shown = [-RUN_DRAW_INTERVAL]  # when the page was last sent an iteration

        def on_iteration(it: Iteration) -> None:
            what = "start" if not self.history else req.method  # a Run from an empty history, as a Step
            if (at := self._append(st, obj, it.theta, it.energy * obj.npix, what)) is None:
                return
            positions[it.index] = at
            if (now := time.perf_counter()) - shown[0] < RUN_DRAW_INTERVAL:
                return  # the end of the Run shows its answer whatever came last
            shown[0] = now
            self._publish(it.theta, obj)
            if limit:
                panels.progress(min(100.0, 100.0 * it.index / limit), running=True)
            panels.fit_status(f"{req.method}: iteration {it.index}" + (f" of at most {limit}" if limit else ""))

        try:
            res = fit(st.scene, req.method, theta0=theta, objective=obj, on_iteration=on_iteration,
                      should_stop=self._stop.is_set, **req.settings)  # fmt: skip
        except Exception as e:
            self._show_last()  # the iterations before it, the last perhaps not yet shown
            panels.fit_status(f"fit failed:\n{fenced(said(e))}")
            panels.progress(0.0, running=False)
            return
        done = 100.0
        if res.stopped:  # how far towards its limit; a Stop of a search with no known end: empty, not "done"
            done = min(100.0, 100.0 * res.iterations / limit) if limit else 0.0
        panels.progress(done, running=False)
        if not self.app.state.same_state(st):  # an Apply, upload or stroke meanwhile: this fit is of the old one
            self._show_last()  # its entries until then, the last perhaps not yet shown
            panels.fit_status(f"{req.method}: stopped at iteration {res.iterations}: the scene changed "
                              "(an Apply, an upload or a stroke) while it ran")  # fmt: skip
            return
        n = obj.n_model  # the result as of the scene from now on: θg, the fitted view as its camera
        self.last = replace(res, theta=res.theta[:n], theta0=res.theta0[:n],
                            history=[replace(h, theta=h.theta[:n]) for h in res.history])  # fmt: skip
        self.seconds += res.seconds
        self._publish(res.theta, obj)
        if obj.view is not None:
            self.app.set_camera(cameras_at(obj, res.theta), st.serial)
        panels.fit_status(f"{req.method}: {ended(req, res)} in {res.seconds:.1f} s, {res.renders} renders"
                          + lowest_note(res, obj.npix, positions))  # fmt: skip

    def stop(self) -> None:
        self._stop.set()

    def join(self) -> None:
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout=30)

    def reset(self) -> None:
        """Stop any fit, forget the history and go back to θ0 (and the scene's own camera)."""
        self.stop()
        self.join()
        with self.app.lock:
            self.history, self._stepper, self.seconds, self.last = (), None, 0.0, None
            st, theta0, cameras0 = self.app.state, self.app.theta0, self.app.cameras0
        if any(v.camera is not c for v, c in zip(st.scene.views, cameras0)):
            self.app.set_camera(cameras0, st.serial)
        self._publish(theta0)
        self.app.panels.progress(0.0, running=False)
        self.app.panels.fit_status("reset to θ0")  # after: a status seen means θ0 is on the sliders and requested

    def jump(self, index: int) -> Entry:
        """Go back to history entry ``index``: its θg, its camera, so its energy."""
        with self.app.lock:
            if not 0 <= index < len(self.history):
                raise InputError(f"history: no entry {index} (there are {len(self.history)})")
            entry, st = self.history[index], self.app.state
            self._stepper = None
        if any(v.camera is not c for v, c in zip(st.scene.views, entry.cameras)):
            self.app.set_camera(entry.cameras, st.serial)
        self.app.panels.show_theta(entry.theta)
        self.app.panels.fit_status(f"history entry {index} ({entry.what}): E {entry.energy:.1f}")
        return entry

    def _show_last(self) -> None:
        """The history, with the θ of its last entry on the sliders, where the scrubber then sits."""
        history = self.history
        if history:
            self._publish(history[-1].theta)
        else:
            self.app.panels.show_history(history)

    def _publish(self, theta: np.ndarray, obj=None) -> None:
        n = obj.n_model if obj is not None else len(theta)
        self.app.panels.show_history(self.history)
        self.app.panels.show_theta(theta[:n])


__all__ = ["Entry", "FitRequest", "Fitter", "ended"]
