"""GUI panels of the workbench, built once per server. Widgets stay private; the app reads typed,
validated properties and calls ``show_*`` to publish; another scene updates the widgets that
depend on it (:meth:`Panels.scene_changed`) instead of rebuilding the page, so the open tab stays.
Callbacks only check what the page sent (:mod:`.inputs`) and forward to the app, which posts work
to its threads."""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import PurePath

import numpy as np
import viser.uplot as uplot
from viser._messages import GuiSliderMark

from ..fit import truth_summary
from ..optimize import DEFAULT_METHOD, METHODS
from ..optimize.gd import GRADIENTS
from .brush import ERASE
from .drawing import instance_labels
from .inputs import InputError, choice, fenced, number, read_upload, shown, upload_image, vector
from .page import PAGE_HEAD, PANEL_QUOTE, SHARED_NOTE, colour_scale, error_position, legend, numbered_listing

NONE_STORED = "(none under the root)"

CLASSIFIERS = ("forest", "gmm")
ERASER = "(erase)"
COST_VMAX = 7.0  # nats per pixel at which the cost view saturates


def marks(points: tuple[tuple[float, str], ...]) -> tuple[GuiSliderMark, ...]:
    """A slider's marks as viser's props hold them: its ``marks=`` exists only at creation, and
    an assigned ``marks`` attribute would be dropped silently."""
    return tuple(GuiSliderMark(float(v), label) for v, label in points)


SETTINGS_OF = {  # which Fit settings each method reads
    "gd": {"γ (gd)", "ε (gd)", "gradient (gd)", "max iterations"},
    "lbfgs": {"max iterations"}, "robust": {"seed"}, "cmaes": {"seed"},
}  # fmt: skip


def _slider_step(p) -> float:
    """A key press moves about 1/100 of the range (rounded up to 1, 2 or 5 × 10ⁿ) unless the
    properties give a ``.step``."""
    span = p.max - p.min
    default = span / 1000 if span else 1e-3
    if span <= 0 or not np.isclose(p.step, default):
        return p.step
    raw = span / 100
    e = 10 ** np.floor(np.log10(raw))
    return float(min((m * e for m in (1, 2, 5, 10) if m * e >= raw * 0.99), default=raw))


class Panels:
    def __init__(self, app, current: str) -> None:
        self.app = app
        self.server = app.server
        self._sliders, self._fixes = [], []
        self.buttons: dict = {}  # label → handle (tests press them as the page does)
        self._prev_energy: float | None = None
        self._history_echo: int | None = None  # the scrubber value we set last
        # the sliders and the θ they request change together: viser runs page callbacks in a pool,
        # in any order, so a read of the sliders must not interleave with a step, jump or reset
        self.theta_lock = threading.RLock()
        self._files_said = {"save": "", "export": ""}
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        gui.add_html(PAGE_HEAD)
        self._energy = gui.add_markdown("**Energy** …")
        self._legend = gui.add_html("")
        self._image = gui.add_image(app.scene.image, label="overlay", format="jpeg")
        self._scale = gui.add_html(colour_scale(COST_VMAX, "cost, nats per pixel"), visible=False)
        self._view = gui.add_dropdown("view", ("labels",))
        self._photo = gui.add_dropdown("photograph", ("-",), visible=False)  # a multi-view scene's views
        b_look = self._button("Look through camera")
        gui.add_html(SHARED_NOTE)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Parameters"):
            self._param_folder = gui.add_folder("θg", expand_by_default=True)
            self._fix_folder = gui.add_folder("fixed during Step / Run", expand_by_default=False)
            up_props = gui.add_upload_button("Load parameters (.properties)", mime_type="text/plain")
            self._param_msg = gui.add_markdown("")
        with tabs.add_tab("Fit"):
            b_step, b_run, b_stop, b_reset = (self._button(n) for n in ("Step", "Run", "Stop", "Reset"))
            b_stop.disabled = True  # until a Run goes (``running``)
            self._status = gui.add_markdown("*ready*")
            self._progress = gui.add_progress_bar(0.0, animated=False)
            self._plot = gui.add_uplot(  # padding: room for the top tick's label
                (np.zeros(1), np.zeros(1)),
                (uplot.Series(label="entry"), uplot.Series(label="energy", stroke="#1f77b4", width=2)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(distr=3, auto=True)},
                axes=(uplot.Axis(label="history entry"), uplot.Axis(size=72, label="E (log)")),
                title="energy per history entry", aspect=1.6, padding=(18, 16, 0, 0))  # fmt: skip
            self._history = gui.add_slider("history", min=0, max=1, step=1, initial_value=0,
                                           disabled=True)  # fmt: skip
            self._history._marks = marks(((0, "none"),))
            with gui.add_folder("settings"):
                self._method = gui.add_dropdown("method", METHODS, initial_value=DEFAULT_METHOD)
                self._fit_view = gui.add_checkbox("estimate the view (orbit yaw, pitch)", False)
                self._settings = {
                    "seed": gui.add_number("seed", 0, min=0, max=2**31 - 1, step=1),
                    "γ (gd)": gui.add_number("γ (gd)", 0.02, min=1e-5, max=10.0, step=1e-3),
                    "ε (gd)": gui.add_number("ε (gd)", 1e-7, min=0.0, max=1.0, step=1e-7),
                    "gradient (gd)": gui.add_dropdown("gradient (gd)", GRADIENTS, initial_value="exact"),
                    "max iterations": gui.add_number("max iterations", 300, min=1, max=100000, step=1),
                }
            self._gamma = self._settings["γ (gd)"]
            with gui.add_folder("results"):
                self._out = gui.add_text("output folder", str(app.out_dir.relative_to(app.root)))
                b_save, b_export = self._button("Save parameters"), self._button("Export")
                b_dl_params, b_dl_res = self._button("Download parameters"), self._button("Download results (.zip)")
                self._files_msg = gui.add_markdown(f"Save and Export write inside `{shown(app.root)}`.")
        with tabs.add_tab("Grammar"):
            self._source = gui.add_text("PSML", app.source, multiline=True)
            b_apply, b_cancel = self._button("Apply"), self._button("Cancel")
            self._grammar_path = gui.add_text("grammar file", "")
            b_gsave, b_revert = self._button("Save grammar"), self._button("Revert")
            self._grammar_msg = gui.add_markdown("")
            with gui.add_folder("numbered source", expand_by_default=False):
                self._listing = gui.add_html("")
            self._tree = gui.add_markdown("")
        with tabs.add_tab("Paint"):
            gui.add_markdown("**Shift+click** paints a dot, **Shift+drag** a box, on the photo in the 3D view "
                             "(press *Look through camera* first). After each stroke a classifier retrains on "
                             "all strokes and the likelihoods, overlay and energy follow.")  # fmt: skip
            self._paint_label = gui.add_dropdown("paint label", (ERASER,))
            self._radius = gui.add_slider("brush radius (px)", min=1, max=40, step=1, initial_value=6)
            self._classifier = gui.add_dropdown("classifier", CLASSIFIERS, initial_value="forest")
            b_undo, b_clear = self._button("Undo stroke"), self._button("Clear strokes")
            self._stored = gui.add_dropdown("stored classifier", app.stored_classifiers() or (NONE_STORED,))
            b_stored = self._button("Apply stored classifier")
            gui.add_markdown("A classifier from `workbench classify --save`, a `.joblib` file under the root "
                             "(never uploaded: such a file runs code when loaded; keep only your own there).")  # fmt: skip
            self._paint_msg = gui.add_markdown("")
        with tabs.add_tab("Scene"):
            self._opacity = gui.add_slider("model opacity", min=0.1, max=1.0, step=0.1, initial_value=1.0)
            self._void = gui.add_checkbox("show void volumes", False)
            self._scene = gui.add_dropdown("scene", tuple(app.scenes), initial_value=current)
            b_open = self._button("Open scene")
            self._folder = gui.add_text("scene folder (under the root)", "")
            b_open_folder = self._button("Open folder")
            up_img = gui.add_upload_button("Upload input image", mime_type="image/*")
            up_lik = gui.add_upload_button("Upload likelihood (LABEL.png)", mime_type="image/*")
            up_scr = gui.add_upload_button("Upload scribbles (PNG, legend colours)", mime_type="image/*")
            self._upload_buttons = {"image": up_img, "likelihood": up_lik, "scribbles": up_scr, "properties": up_props}
            gui.add_markdown("Scribbles: strokes in the legend's label colours (background: white) on a "
                             "transparent or black PNG of the photo's size; a classifier (Paint tab) trained on "
                             "them replaces every likelihood.")  # fmt: skip
            self._scene_msg = gui.add_markdown("")
        self.scene_changed(current)

        g = self._guarded
        self._view.on_update(g(self._set_view, self._show_scene_msg))
        self._photo.on_update(g(self._set_photo, self._show_scene_msg))
        self._void.on_update(lambda _: self.app.rerender())
        self._opacity.on_update(lambda _: self.app.rerender())
        b_look.on_click(lambda e: e.client is not None and self.app.look_through(e.client))
        self._method.on_update(lambda _: self._show_settings())
        b_step.on_click(g(lambda _: self.app.step(), self.fit_status))
        b_run.on_click(g(lambda _: self.app.run(), self.fit_status))
        b_stop.on_click(lambda _: self.app.stop())
        b_reset.on_click(lambda _: self.app.reset())
        self._history.on_update(g(self._history_moved, self.fit_status))
        b_save.on_click(g(lambda _: self._files_done("save", f"Saved `{shown(self.app.save(self._out.value))}`"),
                          self._files_error))  # fmt: skip
        b_export.on_click(g(lambda _: self._files_done("export", f"Exported to `{shown(self.app.export(self._out.value))}`"),
                            self._files_error))  # fmt: skip
        b_dl_params.on_click(g(lambda e: self._download(e, "params.properties", self.app.files.params_text().encode()),
                               self._files_error))  # fmt: skip
        b_dl_res.on_click(g(lambda e: self._download(e, "workbench-result.zip", self.app.files.results_zip()),
                            self._files_error))  # fmt: skip
        b_apply.on_click(lambda _: self.app.apply_grammar(self._source.value))
        b_cancel.on_click(lambda _: self.app.cancel_apply() or self._grammar_said(
            "No Apply is running: Cancel stops one (**Revert** puts back the grammar on screen)."))
        b_gsave.on_click(g(self._save_grammar, self._grammar_said))
        b_revert.on_click(lambda _: self._revert())
        b_undo.on_click(lambda _: self.app.brush.undo() or self.paint_status("nothing to undo"))
        b_clear.on_click(lambda _: self.app.brush.clear())
        b_stored.on_click(g(lambda _: self._apply_stored(), self.paint_status))
        b_open.on_click(g(lambda _: self.app.open_scene(choice(self._scene.value, tuple(self.app.scenes), "scene")),
                          self._show_scene_msg))  # fmt: skip
        b_open_folder.on_click(g(lambda _: self.app.open_folder(self._folder.value), self._show_scene_msg))
        up_img.on_upload(g(lambda e: self._upload_image(e.target.value), self._show_scene_msg))
        up_lik.on_upload(g(lambda e: self._upload_likelihood(e.target.value), self._show_scene_msg))
        up_scr.on_upload(g(lambda e: self._upload_scribbles(e.target.value), self._show_scene_msg))
        up_props.on_upload(g(lambda e: self._upload_properties(e.target.value), self._show_param_msg))

    def _button(self, label: str):
        self.buttons[label] = self.server.gui.add_button(label)
        return self.buttons[label]

    @staticmethod
    def _guarded(action, report):
        """A callback that turns a refused page value (or a bad file) into a message."""
        from ..psml import PSMLError

        def callback(event):
            try:
                action(event)
            except InputError as e:
                report(f"**Refused**: {e}")
            except PSMLError as e:
                report(fenced(e.format(width=PANEL_QUOTE)))
            except OSError as e:  # a folder that cannot be made or written
                report(f"**Could not write**: {shown(e.strerror or type(e).__name__)} "
                       f"(`{shown(e.filename or '')}`)")  # fmt: skip
            except (ValueError, KeyError) as e:
                report(f"**Refused**:\n{fenced(str(e))}")
            except Exception as e:  # a bug, or a render that failed: say so, never a silent traceback
                report(f"**Failed** ({type(e).__name__}):\n{fenced(str(e))}")

        return callback

    # -- another scene --------------------------------------------------------------------------
    def scene_changed(self, name: str) -> None:
        """Point every scene-dependent widget at the app's (new) scene."""
        app = self.app
        labels = app.scene.labels
        self._views = ("labels", "label map", "cost", "classifier argmax", "uncertainty", "guided",
                       *(("instances",) if instance_labels(labels) else ()),
                       *(f"mask: {lab}" for lab in labels))  # fmt: skip
        if self._view.value not in self._views:
            self._view.value = "labels"
            app.view_mode = "labels"
        self._view.options = self._views
        self._legend.content = legend(labels)
        self._paint_labels = (*labels, ERASER)
        self._paint_label.options = self._paint_labels
        self._paint_label.value = labels[1] if len(labels) > 1 else labels[0]
        self._photos = app.scene.view_names if app.scene.others else ("-",)
        self._photo.options = self._photos
        self._photo.value = self._photos[0]
        self._photo.visible = bool(app.scene.others)
        self._scene_names = tuple(app.scenes)
        self._scene.options = self._scene_names
        self._scene.value = name
        self._source.value = app.source
        grammar = app.scene.grammar.file
        self._grammar_path.value = self._relative(grammar) if not grammar.startswith("<") else "workbench-out/grammar.psml"
        self._grammar_msg.content = ""
        self._prev_energy = None
        self.rebuild_sliders()
        self.show_history(())
        self.progress(0.0, running=False)
        self.fit_status("*ready*")
        self._show_settings()
        self._show_tree()
        self._scene_msg.content = f"`{shown(app.scene.path)}`"
        self._paint_msg.content = ""

    def _relative(self, path) -> str:
        try:
            return str(PurePath(path).relative_to(self.app.root))
        except ValueError:
            return f"workbench-out/{PurePath(path).name}"

    # -- typed, validated properties the app reads ---------------------------------------------
    def fit_settings(self) -> tuple[str, dict]:
        """The method and its settings as ``workbench fit`` takes them (seed for the CMA-ES
        methods; γ, ε, the gradient and the iteration limit for gd; the limit for lbfgs)."""
        method = choice(self._method.value, METHODS, "method")
        s = self._settings
        if method in ("robust", "cmaes"):
            return method, {"seed": int(number(s["seed"].value, 0, 2**31 - 1, "seed"))}
        max_iter = int(number(s["max iterations"].value, 1, 100000, "max iterations"))
        if method == "lbfgs":
            return method, {"max_iter": max_iter}
        return method, {"gamma": number(s["γ (gd)"].value, 1e-5, 10.0, "γ"),
                        "eps": number(s["ε (gd)"].value, 0.0, 1.0, "ε"),
                        "gradient": choice(s["gradient (gd)"].value, GRADIENTS, "gradient"),
                        "max_iter": max_iter}  # fmt: skip

    def fixed(self) -> frozenset[str]:
        """The parameters whose fix toggle is on."""
        names = self.app.objective.params.names
        return frozenset(n for n, c in zip(names, self._fixes) if c.value is True)

    @property
    def fit_view(self) -> bool:
        return self._fit_view.value is True

    @property
    def show_void(self) -> bool:
        return self._void.value is True

    @property
    def model_opacity(self) -> float:
        v = self._opacity.value
        return float(v) if isinstance(v, (int, float)) and 0.1 <= v <= 1.0 else 1.0

    def see_through(self, opacity: float = 0.4) -> bool:
        """Lower an opaque model's opacity (the slider shows it); True if it changed."""
        if self.model_opacity < 1.0:
            return False
        self._opacity.value = opacity
        return True

    def brush_settings(self) -> tuple[int, float]:
        """(label index or ERASE, radius in pixels) for the next stroke."""
        lab = choice(self._paint_label.value, self._paint_labels, "paint label")
        k = ERASE if lab == ERASER else self.app.scene.labels.index(lab)
        return k, number(self._radius.value, 1, 40, "brush radius")

    def classifier_kind(self) -> str:
        return choice(self._classifier.value, CLASSIFIERS, "classifier")

    def _show_settings(self) -> None:
        """Show only the settings the chosen method reads."""
        used = SETTINGS_OF.get(self._method.value, set())
        for name, w in self._settings.items():
            w.visible = name in used

    # -- parameters ----------------------------------------------------------------------------
    def rebuild_sliders(self) -> None:
        for w in (*self._sliders, *self._fixes):
            w.remove()
        self._sliders, self._fixes = [], []
        ps = self.app.objective.params
        gui = self.server.gui
        with self._param_folder:
            for p, v in zip(ps.params, self.app.theta):
                s = gui.add_slider(p.name, min=p.min, max=p.max, step=_slider_step(p), initial_value=float(v),
                                   disabled=p.fixed)  # fmt: skip
                s.on_update(self._slider_moved)
                self._sliders.append(s)
        with self._fix_folder:
            for p in ps.params:
                self._fixes.append(gui.add_checkbox(f"fix {p.name}", p.fixed, disabled=p.fixed))

    def _slider_moved(self, event) -> None:
        if event.client is None:  # our own set_slider_values
            return
        with self.theta_lock:
            ps = self.app.objective.params
            try:
                theta = vector([s.value for s in self._sliders], ps.lower, ps.upper)
            except InputError as e:
                # restore first: a message seen means the sliders are back, so a next value is not overwritten
                self.set_slider_values(self.app.theta)
                self._param_msg.content = f"**Refused**: {e}"
                return
            theta = np.where(ps.free, theta, self.app.theta)
            if np.array_equal(theta, self.app.theta):  # the page echoing values we set: not a move
                return
            self.app.set_from_slider(theta)

    def show_theta(self, theta) -> None:
        """Put θ on the sliders and ask for its render, as one step against moves from the page."""
        with self.theta_lock:
            self.set_slider_values(theta)
            self.app.request(theta)

    def set_slider_values(self, theta) -> None:
        ps = self.app.objective.params
        if len(theta) != len(self._sliders):
            return
        with self.server.atomic():
            for s, v in zip(self._sliders, np.clip(theta, ps.lower, ps.upper)):
                s.value = float(v)

    # -- publishing ----------------------------------------------------------------------------
    def show_energy(self, rep, ms: float, values: dict[str, float], label_map: np.ndarray,
                    per_view: dict[str, float] | None = None) -> None:  # fmt: skip
        """The readout; ``label_map`` is every view's, raveled end to end, in a multi-view scene."""
        scene = self.app.scene
        npix = label_map.size
        delta = "" if self._prev_energy is None else f" · Δ {rep.total - self._prev_energy:+,.1f}"
        self._prev_energy = rep.total
        rows = " · ".join(f"{k} {v:,.0f}" for k, v in rep.per_label.items())
        lines = [f"**Energy** {rep.total:.1f} · {rep.total / npix:.4f} per pixel{delta}", rows]
        if per_view:
            lines.append("per view: " + " · ".join(f"{shown(k)} {v:,.0f}" for k, v in per_view.items()))
        truth = truth_summary(scene, values, label_map)  # the numbers `workbench fit` writes
        if truth:
            parts = []
            if "pixel_accuracy" in truth:
                parts.append(f"pixel accuracy {100 * truth['pixel_accuracy']:.1f} % · mean IoU "
                             f"{100 * truth['mean_iou']:.1f} %")  # fmt: skip
            if truth.get("error_pct"):
                worst = max(truth["error_pct"], key=truth["error_pct"].get)
                parts.append(f"worst parameter error {truth['error_pct'][worst]:.1f} % (`{shown(worst)}`)")
            lines.append("vs truth: " + " · ".join(parts))
        lines.append(f"*{ms:.0f} ms derive+render+energy*")
        self._energy.content = "  \n".join(lines)

    def show_image(self, img) -> None:
        self._image.image = img

    def show_error(self, msg: str) -> None:
        self._grammar_msg.content = fenced(msg)

    def fit_status(self, msg: str) -> None:
        self._status.content = msg

    def paint_status(self, msg: str) -> None:
        self._paint_msg.content = msg

    def _show_scene_msg(self, msg: str) -> None:
        self._scene_msg.content = msg

    def _show_param_msg(self, msg: str) -> None:
        self._param_msg.content = msg

    def _files_done(self, which: str, msg: str) -> None:
        self._files_said[which] = msg
        self._files_msg.content = "  \n".join(m for m in self._files_said.values() if m)

    def _files_error(self, msg: str) -> None:
        self._files_msg.content = msg

    def show_history(self, history) -> None:
        """The energy plot (x: history entry, y: E on a log scale) and the scrubber's range."""
        n = len(history)
        with self.server.atomic():
            if not n:
                self._plot.data = (np.zeros(1), np.full(1, np.nan))
            else:
                self._plot.data = (np.arange(n, dtype=float), np.array([e.energy for e in history]))
            self._history.max = max(1, n - 1)  # a slider needs a range: one mark says what there is
            self._history._marks = marks(((0, "0"), (n - 1, str(n - 1))) if n > 1 else ((0, "0" if n else "none"),))
            self._history.value = self._history_echo = max(0, n - 1)
            self._history.disabled = n < 2

    def running(self, on: bool) -> None:
        """A Run goes (``on``): Step is disabled meanwhile (the server refuses it too), Stop only then enabled."""
        self.buttons["Step"].disabled = on
        self.buttons["Stop"].disabled = not on

    def progress(self, value: float, running: bool) -> None:
        self._progress.value = value
        self._progress.animated = running

    def applying(self) -> None:
        self._grammar_msg.content = "*applying…* (the last good model stays live; **Cancel** stops it)"

    def apply_done(self, msg: str, *, ok: bool, sliders: bool = False) -> None:
        if not ok:
            pos = error_position(msg)
            self._grammar_msg.content = f"**Error** (the last good model is kept)\n{fenced(msg)}"
            self._listing.content = numbered_listing(self._source.value, pos[0] if pos else None)
            self._tree.content = ("**Derivation — stale**: the table below is of the last good grammar, not "
                                  "of the text in the editor.\n\n" + self._tree.content.split("\n\n", 1)[-1])  # fmt: skip
            return
        if sliders:
            self.rebuild_sliders()
            self.show_history(())
        self._grammar_msg.content = msg
        self._show_tree()

    def _show_tree(self) -> None:
        app = self.app
        d = app.scene.grammar.derivation(app.objective.values(app.theta))
        rules = Counter((sym, line) for _, sym, line in d.trace)
        labels = Counter(t.label for t in d.model.visible)
        lines = ["**Derivation**", "", "| rule (line) | applied |", "|---|---|"]
        lines += [f"| `{sym}` ({line}) | {n} |" for (sym, line), n in sorted(rules.items(), key=lambda x: x[0][1])]
        lines += ["", "| label | terminals |", "|---|---|"]
        lines += [f"| {lab} | {n} |" for lab, n in labels.items()]
        self._tree.content = "\n".join(lines)
        self._listing.content = numbered_listing(app.source)

    # -- actions -------------------------------------------------------------------------------
    def _set_photo(self, event) -> None:
        if event.client is None or not self.app.scene.others:  # our own scene_changed
            return
        self.app.show_view(choice(self._photo.value, self._photos, "photograph"))

    def _set_view(self, _event) -> None:
        mode = self.app.view_mode = choice(self._view.value, self._views, "view")
        scales = {"cost": (COST_VMAX, "cost, nats per pixel"), "uncertainty": (1.0, "uncertainty (normalised entropy)")}
        if mode in scales:
            self._scale.content = colour_scale(*scales[mode])
        self._scale.visible = mode in scales
        self.app.rerender()

    def _history_moved(self, event) -> None:
        if event.client is None:  # our own show_history
            return
        with self.theta_lock:  # read inside: of two quick moves, the later jump reads the newer value
            if self._history.value == self._history_echo:  # the page echoing the value we set, not a move
                self._history_echo = None
                return
            self._history_echo = None
            n = len(self.app.history)
            self.app.fitter.jump(int(number(self._history.value, 0, max(0, n - 1), "history")))

    def _download(self, event, name: str, content: bytes) -> None:
        if event.client is None:
            return
        event.client.send_file_download(name, content, save_immediately=True)
        self._files_done("export", f"Sent `{name}` ({len(content):,} bytes) to this browser.")

    def _save_grammar(self, _event) -> None:
        path = self.app.files.save_grammar(self._grammar_path.value, self._source.value)
        self._grammar_said(f"Saved the editor's text to `{shown(path)}`.")

    def _grammar_said(self, msg: str) -> None:
        self._grammar_msg.content = msg

    def _revert(self) -> None:
        self._source.value = self.app.source
        self._grammar_msg.content = "Reverted to the grammar on screen (the last one applied)."
        self._show_tree()

    def _upload_image(self, f) -> None:
        st = self.app.state
        cam = st.shown.camera
        if self.app.set_image(read_upload(f.name, f.content, (cam.height, cam.width), "RGB"), st.serial):
            self._scene_msg.content = f"Input image `{shown(f.name)}` loaded."

    def _upload_likelihood(self, f) -> None:
        from ..io import gray01

        st = self.app.state
        label = PurePath(str(f.name)).stem.lower()
        if label not in st.scene.labels:
            raise InputError(f"`{shown(f.name)}`: no label {shown(label)!r} in this scene (labels: "
                             f"{', '.join(st.scene.labels)}); name the file LABEL.png")  # fmt: skip
        cam = st.shown.camera
        layer = gray01(upload_image(f.name, f.content, (cam.height, cam.width)), shown(f.name))
        if self.app.set_likelihood_layer(label, layer, st.serial, image=st.shown.image):
            self._scene_msg.content = f"Likelihood for **{label}** loaded from `{shown(f.name)}`."
        else:
            self._scene_msg.content = (f"Likelihood `{shown(f.name)}` not used: another photo or scene is shown "
                                       "since it was uploaded; upload it again for it.")  # fmt: skip

    def _upload_scribbles(self, f) -> None:
        from ..classify import classify_scribbles, photo_size_error

        st = self.app.state
        cam = st.shown.camera
        if why := photo_size_error(cam.width, cam.height):
            raise InputError(f"`{shown(f.name)}`: {why}")
        img = read_upload(f.name, f.content, (cam.height, cam.width), "RGBA")
        kind = self.classifier_kind()
        self._scene_msg.content = f"Training a {kind} classifier on `{shown(f.name)}`…"
        image = st.shown.image
        try:
            prob, clf = classify_scribbles(image, img, st.scene.labels, kind)
        except ValueError as e:
            raise InputError(f"`{shown(f.name)}`: {e}. Paint strokes in the legend's colours.") from None
        if self.app.set_likelihood(prob, st.serial, image=image):
            self._scene_msg.content = (f"Likelihoods from **{kind}** on `{shown(f.name)}` ({clf.trained_on} "
                                       f"scribbled pixels, T = {clf.temperature:.2f}).")  # fmt: skip
        else:
            self._scene_msg.content = (f"Scribbles `{shown(f.name)}` not used: another photo or scene is shown "
                                       "since they were uploaded; upload them again for it.")  # fmt: skip

    def _apply_stored(self) -> None:
        picked, names = self._stored.value, self.app.stored_classifiers()
        self._stored.options = names or (NONE_STORED,)  # files saved since the page opened
        if not names:
            raise InputError("no `.joblib` classifier under the root: save one with `workbench classify --save`")
        name = choice(picked, names, "stored classifier")  # the page's value, before the options reset it
        self._stored.value = name
        self.paint_status("Classifying the photo…")
        self.paint_status(self.app.apply_classifier(name))

    def _upload_properties(self, f) -> None:
        theta = self.app.files.load_properties(f.name, f.content)
        self._param_msg.content = f"θ from `{shown(f.name)}` ({len(theta)} parameters)."
