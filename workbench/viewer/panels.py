"""GUI panels of the workbench. Widgets stay private; the app reads typed, validated properties
and calls ``show_*`` to publish. Callbacks only check what the page sent (:mod:`.inputs`) and
forward to the app, which posts work to its threads."""

from __future__ import annotations

from collections import Counter

import numpy as np
import viser.uplot as uplot

from ..optimize import METHODS
from ..optimize.gd import GRADIENTS
from ..palette import label_colors
from .inputs import InputError, choice, fenced, number, read_upload, shown, upload_image, vector

CLASSIFIERS = ("forest", "gmm")


class Panels:
    def __init__(self, app, scene_names: tuple[str, ...], current: str) -> None:
        self.app = app
        self.server = app.server
        self._sliders = []
        self.buttons: dict = {}  # label → handle (tests press them as the page does)
        self._scene_names = scene_names
        labels = app.scene.labels
        self._views = ("labels", "label map", "cost", *(f"mask: {lab}" for lab in labels))
        gui = self.server.gui
        gui.reset()
        gui.configure_theme(control_width="large")
        self._energy = gui.add_markdown("**Energy** …")
        swatches = "".join(
            f'<span style="display:inline-block;margin-right:10px"><span style="display:inline-block;'
            f"width:11px;height:11px;background:rgb({int(r * 255)},{int(g * 255)},{int(b_ * 255)});"
            f'border:1px solid #888;margin-right:4px"></span>{lab}</span>'
            for lab, (r, g, b_) in label_colors(labels).items()
        )  # labels are identifiers (checked where they enter), safe in HTML
        gui.add_html(f'<div style="font-size:0.85em;padding:2px 0">{swatches}</div>')
        self._image = gui.add_image(app.scene.image, label="overlay", format="jpeg")
        self._view = gui.add_dropdown("view", self._views)
        self._void = gui.add_checkbox("show void volumes", False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Parameters"):
            self._param_folder = gui.add_folder("θg", expand_by_default=True)
            self._param_msg = gui.add_markdown("")
        with tabs.add_tab("Fit"):
            self._method = gui.add_dropdown("method", METHODS, initial_value="gd")
            self._seed = gui.add_number("seed (robust, cmaes)", 0, min=0, max=2**31 - 1, step=1)
            self._gamma = gui.add_number("γ (gd)", 0.02, min=1e-5, max=10.0, step=1e-3)
            self._eps = gui.add_number("ε (gd)", 1e-7, min=0.0, max=1.0, step=1e-7)
            self._gradient = gui.add_dropdown("gradient (gd)", GRADIENTS, initial_value="exact")
            self._max_iter = gui.add_number("max iterations (gd)", 300, min=1, max=100000, step=1)
            b_step, b_run, b_stop, b_reset = (self._button(n) for n in ("Step", "Run", "Stop", "Reset"))
            self._progress = gui.add_progress_bar(0.0, animated=False)
            self._plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)), (uplot.Series(label="iteration"),
                                             uplot.Series(label="energy", stroke="#1f77b4", width=2)),
                title="energy per iteration", aspect=2.0)  # fmt: skip
            self._out = gui.add_text("output folder", str(app.out_dir.relative_to(app.root)))
            b_save, b_export = self._button("Save parameters"), self._button("Export")
            self._fit_msg = gui.add_markdown(f"Save and Export write inside `{shown(app.root)}`.")
        with tabs.add_tab("Grammar"):
            self._source = gui.add_text("PSML", app.source, multiline=True)
            b_apply, b_cancel = self._button("Apply"), self._button("Cancel")
            self._grammar_msg = gui.add_markdown("")
            self._tree = gui.add_markdown("")
        with tabs.add_tab("Scene"):
            self._scene = gui.add_dropdown("scene", scene_names, initial_value=current)
            b_open = self._button("Open scene")
            up_img = gui.add_upload_button("Upload input image", mime_type="image/*")
            up_lik = gui.add_upload_button("Upload likelihood (LABEL.png)", mime_type="image/*")
            self._classifier = gui.add_dropdown("classifier", CLASSIFIERS, initial_value="forest")
            up_scr = gui.add_upload_button("Upload scribbles (PNG, legend colours)", mime_type="image/*")
            self._upload_buttons = {"image": up_img, "likelihood": up_lik, "scribbles": up_scr}
            gui.add_markdown("Scribbles: strokes in the legend's label colours (background: white) on a "
                             "transparent or black PNG of the photo's size; a classifier trained on them "
                             "replaces every likelihood.")  # fmt: skip
            self._scene_msg = gui.add_markdown(f"`{shown(app.scene.path)}`")
        self.rebuild_sliders()
        self._show_tree()

        self._view.on_update(self._guarded(self._set_view, self._show_scene_msg))
        self._void.on_update(lambda _: self.app.request(self.app.theta))
        b_step.on_click(self._guarded(lambda _: self.app.step(), self.show_fit_message))
        b_run.on_click(self._guarded(lambda _: self.app.run(), self.show_fit_message))
        b_stop.on_click(lambda _: self.app.stop())
        b_reset.on_click(lambda _: self.app.reset())
        b_save.on_click(self._guarded(lambda _: self._said(f"Saved `{shown(self.app.save(self._out.value))}`"),
                                      self.show_fit_message))  # fmt: skip
        b_export.on_click(self._guarded(lambda _: self._said(f"Exported to `{shown(self.app.export(self._out.value))}`"),
                                        self.show_fit_message))  # fmt: skip
        b_apply.on_click(lambda _: self.app.apply_grammar(self._source.value))
        b_cancel.on_click(lambda _: self.app.cancel_apply())
        b_open.on_click(self._guarded(lambda _: self.app.open_scene(choice(self._scene.value, self._scene_names,
                                                                           "scene")), self._show_scene_msg))  # fmt: skip
        up_img.on_upload(self._guarded(lambda e: self._upload_image(e.target.value), self._show_scene_msg))
        up_lik.on_upload(self._guarded(lambda e: self._upload_likelihood(e.target.value), self._show_scene_msg))
        up_scr.on_upload(self._guarded(lambda e: self._upload_scribbles(e.target.value), self._show_scene_msg))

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
                report(fenced(str(e)))
            except OSError as e:  # a folder that cannot be made or written
                report(f"**Could not write**: {shown(e.strerror or type(e).__name__)} "
                       f"(`{shown(e.filename or '')}`)")  # fmt: skip
            except ValueError as e:
                report(f"**Refused**:\n{fenced(str(e))}")

        return callback

    def _said(self, text: str) -> None:
        self._fit_msg.content = text

    # -- typed, validated properties the app reads ---------------------------------------------
    def fit_settings(self) -> tuple[str, dict]:
        """The method and its settings as ``workbench fit`` takes them (seed for the CMA-ES
        methods; γ, ε, the gradient and the iteration limit for gd; the limit for lbfgs)."""
        method = choice(self._method.value, METHODS, "method")
        if method in ("robust", "cmaes"):
            return method, {"seed": int(number(self._seed.value, 0, 2**31 - 1, "seed"))}
        if method == "lbfgs":
            return method, {"max_iter": int(number(self._max_iter.value, 1, 100000, "max iterations"))}
        return method, {"gamma": number(self._gamma.value, 1e-5, 10.0, "γ"),
                        "eps": number(self._eps.value, 0.0, 1.0, "ε"),
                        "gradient": choice(self._gradient.value, GRADIENTS, "gradient"),
                        "max_iter": int(number(self._max_iter.value, 1, 100000, "max iterations"))}  # fmt: skip

    @property
    def show_void(self) -> bool:
        return self._void.value is True

    # -- parameters ----------------------------------------------------------------------------
    def rebuild_sliders(self) -> None:
        for s in self._sliders:
            s.remove()
        self._sliders = []
        ps = self.app.objective.params
        with self._param_folder:
            for p, v in zip(ps.params, self.app.theta):
                s = self.server.gui.add_slider(p.name, min=p.min, max=p.max, step=p.step,
                                               initial_value=float(v), disabled=p.fixed)  # fmt: skip
                s.on_update(self._slider_moved)
                self._sliders.append(s)

    def _slider_moved(self, event) -> None:
        if event.client is None:  # our own set_slider_values
            return
        ps = self.app.objective.params
        try:
            theta = vector([s.value for s in self._sliders], ps.lower, ps.upper)
        except InputError as e:
            self._param_msg.content = f"**Refused**: {e}"
            self.set_slider_values(self.app.theta)
            return
        self.app.set_from_slider(np.where(ps.free, theta, self.app.theta))

    def set_slider_values(self, theta) -> None:
        ps = self.app.objective.params
        if len(theta) != len(self._sliders):
            return
        with self.server.atomic():
            for s, v in zip(self._sliders, np.clip(theta, ps.lower, ps.upper)):
                s.value = float(v)

    # -- publishing ----------------------------------------------------------------------------
    def show_energy(self, rep, ms: float) -> None:
        rows = " · ".join(f"{k} {v:,.0f}" for k, v in rep.per_label.items())
        self._energy.content = f"**Energy** {rep.total:.1f}  \n{rows}  \n*{ms:.0f} ms derive+render+energy*"

    def show_image(self, img) -> None:
        self._image.image = img

    def show_error(self, msg: str) -> None:
        self._grammar_msg.content = fenced(msg)

    def show_fit_message(self, msg: str) -> None:
        self._fit_msg.content = msg

    def _show_scene_msg(self, msg: str) -> None:
        self._scene_msg.content = msg

    def show_history(self, history) -> None:
        if not history:
            self._plot.data = (np.zeros(1), np.zeros(1))
            return
        it, e = np.array(history, float).T
        self._plot.data = (it, e)

    def progress(self, value: float, running: bool) -> None:
        self._progress.value = value
        self._progress.animated = running

    def applying(self) -> None:
        self._grammar_msg.content = "*applying…* (the last good model stays live; **Cancel** stops it)"

    def apply_done(self, msg: str, *, ok: bool, sliders: bool = False) -> None:
        if not ok:
            self._grammar_msg.content = f"**Error** (the last good model is kept)\n{fenced(msg)}"
            self._tree.content = "*(derivation of the last good grammar)*\n\n" + self._tree.content.split("\n\n", 1)[-1]
            return
        if sliders:
            self.rebuild_sliders()
        self._grammar_msg.content = msg
        self._show_tree()

    def _show_tree(self) -> None:
        app = self.app
        d = app.scene.grammar.derivation(app.objective.values(app.theta))
        rules = Counter((sym, line) for _, sym, line in d.trace)
        labels = Counter(t.label for t in d.model.visible)
        lines = ["**Derivation**", "", "| rule (line) | applied |", "|---|---|"]
        lines += [
            f"| `{sym}` ({line}) | {n} |" for (sym, line), n in sorted(rules.items(), key=lambda x: x[0][1])
        ]
        lines += ["", "| label | terminals |", "|---|---|"]
        lines += [f"| {lab} | {n} |" for lab, n in labels.items()]
        self._tree.content = "\n".join(lines)

    # -- actions -------------------------------------------------------------------------------
    def _set_view(self, _event) -> None:
        self.app.view_mode = choice(self._view.value, self._views, "view")
        self.app.request(self.app.theta)

    def _upload_image(self, f) -> None:
        cam = self.app.scene.camera
        self.app.set_image(read_upload(f.name, f.content, (cam.height, cam.width), "RGB"))
        self._scene_msg.content = f"Input image `{shown(f.name)}` loaded."

    def _upload_likelihood(self, f) -> None:
        from pathlib import PurePath

        from ..io import gray01

        st = self.app.state
        label = PurePath(str(f.name)).stem.lower()
        if label not in st.scene.labels:
            raise InputError(f"`{shown(f.name)}`: no label {shown(label)!r} in this scene (labels: "
                             f"{', '.join(st.scene.labels)}); name the file LABEL.png")  # fmt: skip
        cam = st.scene.camera
        layer = gray01(upload_image(f.name, f.content, (cam.height, cam.width)), shown(f.name))
        if self.app.set_likelihood_layer(label, layer, st.serial):
            self._scene_msg.content = f"Likelihood for **{label}** loaded from `{shown(f.name)}`."

    def _upload_scribbles(self, f) -> None:
        from ..classify import classify_scribbles

        st = self.app.state
        cam = st.scene.camera
        img = read_upload(f.name, f.content, (cam.height, cam.width), "RGBA")
        kind = choice(self._classifier.value, CLASSIFIERS, "classifier")
        self._scene_msg.content = f"Training a {kind} classifier on `{shown(f.name)}`…"
        try:
            prob, clf = classify_scribbles(st.scene.image, img, st.scene.labels, kind)
        except ValueError as e:
            raise InputError(f"`{shown(f.name)}`: {e}. Paint strokes in the legend's colours.") from None
        if self.app.set_likelihood(prob, st.serial):
            self._scene_msg.content = (f"Likelihoods from **{kind}** on `{shown(f.name)}` ({clf.trained_on} "
                                       f"scribbled pixels, T = {clf.temperature:.2f}).")  # fmt: skip
