"""Files to and from the page: Save/Export into folders under the served root, downloads to the
browser (``send_file_download``), a ``.properties`` upload as θ, the grammar editor's Save.

Paths from the page are checked with :func:`~.inputs.inside` (within ``--root``, never through a
symlink out); uploaded text is parsed, never evaluated."""

from __future__ import annotations

import difflib
import io
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from ..fit import FitResult, write_fit
from ..io import child, write_text_atomic
from ..optimize import Iteration
from ..psml import format_properties, parse_properties, write_properties
from ..psml.properties import META_SUFFIXES
from .inputs import MAX_UPLOAD_BYTES, InputError, inside, shown

MAX_GRAMMAR_BYTES = 256 << 10
MAX_PROPERTIES_BYTES = 1 << 20


def theta_from_properties(name: str, content: bytes, params) -> np.ndarray:
    """θ from an uploaded properties file: values for the grammar's own parameters (metadata keys
    ignored), each within its bounds; a parameter it leaves out keeps its θ0 value."""
    if len(content) > MAX_PROPERTIES_BYTES:
        raise InputError(f"`{shown(name)}` is larger than {MAX_PROPERTIES_BYTES >> 20} MiB")
    try:
        text = content.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"`{shown(name)}` is not UTF-8 text: upload a .properties file") from None
    props = parse_properties(text, shown(name))
    known = set(params.names)
    keys = [k for k in props.keys() if not k.endswith(META_SUFFIXES)]  # noqa: SIM118
    unknown = [k for k in keys if k not in known]  # in file order: the first is the one shown
    if unknown:
        line, col = props.positions.get(unknown[0], (None, None))
        close = difflib.get_close_matches(unknown[0], params.names, 1)
        more = f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""
        raise InputError(f"`{shown(name)}`:{line}:{col} sets {shown(unknown[0])}{more}, which this grammar does "
                         "not have" + (f": did you mean {close[0]}?" if close else
                                       f" (its parameters: {', '.join(params.names)})"))  # fmt: skip
    if not keys:
        raise InputError(f"`{shown(name)}` sets none of this grammar's parameters ({', '.join(params.names)})")
    fixed = [k for k in keys if params[k].fixed]
    if fixed:
        raise InputError(f"`{shown(name)}` sets {', '.join(shown(k) for k in fixed[:5])}, fixed in this scene's "
                         "properties (`.fixed = true`): leave it out")  # fmt: skip
    theta = params.values.copy()
    for k in keys:
        i = params.names.index(k)
        v, p = props.number(k), params.params[i]
        if not p.min <= v <= p.max:
            raise props.error(k, f"{k} = {v:g} lies outside its bounds [{p.min:g}, {p.max:g}]",
                              "move it inside, or widen the bounds in the scene's properties")  # fmt: skip
        theta[i] = v
    return theta


class Files:
    def __init__(self, app) -> None:
        self.app = app

    def folder(self, text: str) -> Path:
        """The page's output folder, which must lie inside the served root."""
        self.app.out_dir = inside(self.app.root, text, "output folder")
        return self.app.out_dir

    def _snapshot(self):
        with self.app.lock:
            return self.app.state, self.app.theta.copy()

    def params_text(self) -> str:
        st, theta = self._snapshot()
        return format_properties(st.objective.params.with_values(theta), header=f"saved from the workbench: {st.scene.path}")

    def save(self, folder: str | None = None) -> Path:
        out = self.folder(folder) if folder is not None else self.app.out_dir
        st, theta = self._snapshot()
        path = out / "params.properties"
        write_properties(path, st.objective.params.with_values(theta), header=f"saved from the workbench: {st.scene.path}")
        return path

    def result(self) -> FitResult:
        """The fit behind the θ on screen: the last Run if θ is still its result, else the history
        since the last Reset (Steps, jumps, slider moves) ending at θ."""
        st, theta = self._snapshot()
        fitter, obj = self.app.fitter, st.objective
        res = fitter.last
        if res is not None and np.array_equal(res.theta[: obj.n_model], theta):
            return res
        npix, hist = obj.npix, fitter.history
        its = [Iteration(i, e.theta[: obj.n_model], e.energy / npix, 0, 0) for i, e in enumerate(hist[:-1])]
        energy = obj.report(theta).total  # not the last render's: that may still be of the θ before
        its.append(Iteration(len(its), theta, energy / npix, 0, 0))
        what = "manual" if not hist else "steps"
        return FitResult(what, st.theta0, theta, energy, obj.report(st.theta0).total, its,
                         seconds=fitter.seconds)  # fmt: skip

    def export(self, folder: str | None = None) -> Path:
        """Every file ``workbench fit`` writes, for the θ on screen, and each fitted view's
        ``camera.toml``: one result set, so an Export after Reset leaves no stale camera."""
        out = self.folder(folder) if folder is not None else self.app.out_dir
        st, _ = self._snapshot()
        res = self.result()
        how = {"manual": "sliders set by hand", "steps": "Step clicks"}.get(res.method, f"Run with --method {res.method}")
        write_fit(st.scene, st.objective, res, out, command=f"the browser workbench ({how})",
                  extra=self._cameras(st))  # fmt: skip
        return out

    def _cameras(self, st):
        """``write_fit``'s ``extra``: a fitted view's camera, to paste into scene.toml (per view of
        a multi-view scene: ``NAME/camera.toml``)."""
        from ..synth import camera_toml

        files = []
        for v, cam0 in zip(st.scene.views, self.app.cameras0):
            cam = v.camera
            if cam is cam0:
                continue
            table = {"width": cam.width, "height": cam.height, "eye": cam.eye.tolist(),
                     "target": (cam.eye - cam.pose[:3, 2] * self.app.photo_depth).tolist(),
                     "up": cam.pose[:3, 1].tolist(), "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                     "znear": cam.znear, "zfar": cam.zfar}  # fmt: skip
            parts = (v.name, "camera.toml") if st.scene.others else ("camera.toml",)
            files.append((parts, f"# the view fitted in the browser workbench\n{camera_toml(table)}"))

        def extra(stage: Path) -> None:
            for parts, text in files:
                write_text_atomic(child(stage, *parts), text)

        return extra

    def results_zip(self) -> bytes:
        """:meth:`export`'s files as one zip, for a download."""
        st, _ = self._snapshot()
        res = self.result()
        buf = io.BytesIO()
        with tempfile.TemporaryDirectory(prefix="workbench-export-") as tmp:
            write_fit(st.scene, st.objective, res, Path(tmp) / "result", command="the browser workbench (download)",
                      extra=self._cameras(st))  # fmt: skip
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
                for f in sorted((Path(tmp) / "result").rglob("*")):
                    if f.is_file():
                        z.write(f, f.relative_to(tmp))
        return buf.getvalue()

    def save_grammar(self, path_text: str, text: str) -> Path:
        """Write the editor's text to a ``.psml`` file inside the root (even if it does not parse:
        the editor's work is never lost)."""
        if not isinstance(text, str) or len(text.encode("utf-8", "replace")) > MAX_GRAMMAR_BYTES:
            raise InputError(f"the grammar text must be at most {MAX_GRAMMAR_BYTES >> 10} KiB")
        path = inside(self.app.root, path_text, "grammar file")
        if path.suffix != ".psml":
            raise InputError(f"`{shown(path_text)}`: a grammar file name ends in .psml")
        if path.is_dir():
            raise InputError(f"`{shown(path_text)}` is a folder; give a file name ending in .psml")
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_text_atomic(path, text)

    def load_properties(self, name: str, content: bytes) -> np.ndarray:
        st, _ = self._snapshot()
        theta = theta_from_properties(name, content, st.objective.model_params)  # a PSMLError is shown fenced
        with self.app.panels.theta_lock:  # so no Step between the two keeps its old stepper
            self.app.fitter.forget_stepper()
            self.app.panels.show_theta(theta)
        return theta


__all__ = ["MAX_UPLOAD_BYTES", "Files", "theta_from_properties"]
