"""GUI panels of the workbench. Widgets stay private; the app reads typed properties and calls
``show_*`` to publish. Callbacks only forward to the app (which posts work to its worker)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import viser.uplot as uplot

from ..optimize import METHODS


class Panels:
    def __init__(self, app) -> None:
        self.app = app
        self.server = app.server
        self._sliders = []
        self._syncing = False
        gui = self.server.gui
        gui.reset()
        gui.configure_theme(control_width="large")
        self._energy = gui.add_markdown("**Energy** …")
        from ..palette import label_colors

        swatches = "".join(
            f'<span style="display:inline-block;margin-right:10px"><span style="display:inline-block;'
            f"width:11px;height:11px;background:rgb({int(r * 255)},{int(g * 255)},{int(b_ * 255)});"
            f'border:1px solid #888;margin-right:4px"></span>{lab}</span>'
            for lab, (r, g, b_) in label_colors(app.scene.labels).items()
        )
        gui.add_html(f'<div style="font-size:0.85em;padding:2px 0">{swatches}</div>')
        self._image = gui.add_image(app.scene.image, label="overlay", format="jpeg")
        self._view = gui.add_dropdown("view", ("labels", "label map", "cost",
                                               *(f"mask: {lab}" for lab in app.scene.labels)))  # fmt: skip
        self._void = gui.add_checkbox("show void volumes", False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Parameters"):
            self._param_folder = gui.add_folder("θg", expand_by_default=True)
        with tabs.add_tab("Fit"):
            self._method = gui.add_dropdown("method", METHODS, initial_value="gd")
            self._gamma = gui.add_number("γ (gd)", 0.02, min=1e-5, max=10.0, step=1e-3)
            self._eps = gui.add_number("ε (gd)", 1e-6, min=0.0, max=1.0, step=1e-7)
            self._max_iter = gui.add_number("max iterations (gd)", 200, min=1, max=100000, step=1)
            b_step, b_run = gui.add_button("Step"), gui.add_button("Run")
            b_stop, b_reset = gui.add_button("Stop"), gui.add_button("Reset")
            self._progress = gui.add_progress_bar(0.0, animated=False)
            self._plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)), (uplot.Series(label="iteration"),
                                             uplot.Series(label="energy", stroke="#1f77b4", width=2)),
                title="energy per iteration", aspect=2.0)  # fmt: skip
            self._out = gui.add_text("output folder", str(app.out_dir))
            b_save, b_export = gui.add_button("Save parameters"), gui.add_button("Export")
            self._fit_msg = gui.add_markdown("")
        with tabs.add_tab("Grammar"):
            self._source = gui.add_text("PSML", app.source, multiline=True)
            b_apply = gui.add_button("Apply")
            self._grammar_msg = gui.add_markdown("")
            self._tree = gui.add_markdown("")
        with tabs.add_tab("Scene"):
            from .app import scenes_available

            names = scenes_available() or ["three_blocks"]
            current = Path(app.scene.path).parent.name
            self._scene = gui.add_dropdown("scene", names,
                                           initial_value=current if current in names else names[0])  # fmt: skip
            b_open = gui.add_button("Open scene")
            up_img = gui.add_upload_button("Upload input image", mime_type="image/*")
            up_lik = gui.add_upload_button("Upload likelihood (LABEL.png)", mime_type="image/*")
            self._classifier = gui.add_dropdown("classifier", ("forest", "gmm"), initial_value="forest")
            up_scr = gui.add_upload_button("Upload scribbles (PNG, legend colours)", mime_type="image/*")
            gui.add_markdown("Scribbles: strokes in the legend's label colours (background: white) on a "
                             "transparent or black PNG of the photo's size; a classifier trained on them "
                             "replaces every likelihood.")  # fmt: skip
            self._scene_msg = gui.add_markdown(f"`{app.scene.path}`")
        self.rebuild_sliders()
        self._show_tree()

        self._view.on_update(lambda _: self._set_view())
        self._void.on_update(lambda _: self._toggle_void())
        b_step.on_click(lambda _: self.app.step())
        b_run.on_click(lambda _: self.app.run())
        b_stop.on_click(lambda _: self.app.stop())
        b_reset.on_click(lambda _: self.app.reset())
        b_save.on_click(lambda _: self._save())
        b_export.on_click(lambda _: self._export())
        b_apply.on_click(lambda _: self._apply())
        b_open.on_click(lambda _: self._open())
        up_img.on_upload(lambda e: self._upload_image(e.target.value))
        up_lik.on_upload(lambda e: self._upload_likelihood(e.target.value))
        up_scr.on_upload(lambda e: self._upload_scribbles(e.target.value))

    # -- typed properties the app reads --------------------------------------------------------
    @property
    def method(self) -> str:
        return self._method.value

    @property
    def gamma(self) -> float:
        return float(self._gamma.value)

    @property
    def eps(self) -> float:
        return float(self._eps.value)

    @property
    def max_iter(self) -> int:
        return int(self._max_iter.value)

    @property
    def show_void(self) -> bool:
        return bool(self._void.value)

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
                s.on_update(lambda _: self._slider_moved())
                self._sliders.append(s)

    def _slider_moved(self) -> None:
        if self._syncing:
            return
        self.app.set_from_slider(np.array([s.value for s in self._sliders], float))

    def set_slider_values(self, theta) -> None:
        self._syncing = True
        try:
            with self.server.atomic():
                for s, v in zip(self._sliders, theta):
                    s.value = float(np.clip(v, s.min, s.max))
        finally:
            self._syncing = False

    # -- publishing ----------------------------------------------------------------------------
    def show_energy(self, rep, ms: float) -> None:
        rows = " · ".join(f"{k} {v:,.0f}" for k, v in rep.per_label.items())
        self._energy.content = f"**Energy** {rep.total:.1f}  \n{rows}  \n*{ms:.0f} ms derive+render+energy*"

    def show_image(self, img) -> None:
        self._image.image = img

    def show_error(self, msg: str) -> None:
        self._grammar_msg.content = f"```\n{msg}\n```"

    def show_history(self, history) -> None:
        if not history:
            self._plot.data = (np.zeros(1), np.zeros(1))
            return
        it, e = np.array(history, float).T
        self._plot.data = (it, e)

    def progress(self, value: float, running: bool) -> None:
        self._progress.value = value
        self._progress.animated = running

    def _show_tree(self) -> None:
        d = self.app.scene.grammar.derivation(self.app.objective.values(self.app.theta))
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
    def _set_view(self) -> None:
        self.app.view_mode = self._view.value
        self.app.request(self.app.theta)

    def _toggle_void(self) -> None:
        self.app.request(self.app.theta)

    def _apply(self) -> None:
        err = self.app.apply_grammar(self._source.value)
        if err:
            self._grammar_msg.content = f"**Error** (the last good model is kept)\n```\n{err}\n```"
        else:
            self._grammar_msg.content = "Applied."
            self._show_tree()

    def _open(self) -> None:
        from .app import DATASETS

        try:
            self.app.open_scene(DATASETS / self._scene.value / "scene.toml")
        except Exception as e:
            self._scene_msg.content = f"**Error**\n```\n{e}\n```"

    def _save(self) -> None:
        self.app.out_dir = Path(self._out.value)
        self._fit_msg.content = f"Saved `{self.app.save()}`"

    def _export(self) -> None:
        self.app.out_dir = Path(self._out.value)
        self._fit_msg.content = f"Exported to `{self.app.export()}`"

    def _read(self, f, mode: str):
        """The uploaded image at the scene's size, or None with the reason shown."""
        from .uploads import read_upload

        cam = self.app.scene.camera
        img, err = read_upload(f.name, f.content, (cam.height, cam.width), mode)
        if err:
            self._scene_msg.content = f"**Error**: {err}"
        return img

    def _upload_image(self, f) -> None:
        img = self._read(f, "RGB")
        if img is None:
            return
        self.app.set_image(img)
        self._scene_msg.content = f"Input image `{f.name}` loaded."

    def _upload_likelihood(self, f) -> None:
        from ..likelihood import from_probabilities

        s = self.app.scene
        label = Path(f.name).stem.lower()
        if label not in s.labels:
            self._scene_msg.content = (
                f"**Error**: `{f.name}`: no label {label!r} in this scene "
                f"(labels: {', '.join(s.labels)}); name the file LABEL.png"
            )
            return
        img = self._read(f, "L")
        if img is None:
            return
        from skimage.filters import gaussian

        prob = s.likelihood.prob.copy()
        layer = img.astype(np.float32) / 255.0
        if s.blur_sigma > 0:
            layer = gaussian(layer, sigma=s.blur_sigma, mode="nearest", preserve_range=True)
        prob[s.labels.index(label)] = layer
        self.app.set_likelihood(from_probabilities(prob, s.labels))
        self._scene_msg.content = f"Likelihood for **{label}** loaded from `{f.name}`."

    def _upload_scribbles(self, f) -> None:
        from ..classify import classify_scribbles
        from ..likelihood import from_probabilities

        s = self.app.scene
        img = self._read(f, "RGBA")
        if img is None:
            return
        kind = self._classifier.value
        self._scene_msg.content = f"Training a {kind} classifier on `{f.name}`…"
        try:
            prob, clf = classify_scribbles(s.image, img, s.labels, kind)
        except ValueError as e:
            self._scene_msg.content = f"**Error**: `{f.name}`: {e}. Paint strokes in the legend's colours."
            return
        self.app.set_likelihood(from_probabilities(prob, s.labels, blur_sigma=s.blur_sigma))
        self._scene_msg.content = (f"Likelihoods from **{kind}** on `{f.name}` ({clf.trained_on} scribbled pixels, "
                                   f"T = {clf.temperature:.2f}).")  # fmt: skip


def build_panels(app) -> Panels:
    return Panels(app)
