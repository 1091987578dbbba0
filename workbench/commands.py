"""The pipeline's sub-commands (check, derive, render, fit, synth, fit-many, serve; classify and parse
are in :mod:`workbench.learning_cli`)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from . import learning_cli
from .psml import PSMLError

DEFAULT_SCENE = Path(__file__).resolve().parent.parent / "datasets" / "three_blocks" / "scene.toml"


def _sets(pairs: list[tuple[str, float]] | None) -> dict[str, float]:
    return dict(pairs or [])


def _set_pair(item: str) -> tuple[str, float]:
    """An argparse ``type`` for ``--set``: NAME=NUMBER, the number finite (a malformed option
    exits 2, as argparse's own errors do)."""
    key, sep, value = item.partition("=")
    try:
        if not sep or not key.strip() or not math.isfinite(v := float(value)):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"{item!r}: expected NAME=NUMBER (a finite number), e.g. "
                                         "building.width=10") from None  # fmt: skip
    return key.strip(), v


def _number(kind: type, lo: float | None = None, *, above: bool = False, hi: float | None = None):
    """An argparse ``type``: a finite number of ``kind`` ≥ ``lo`` (> ``lo`` with ``above``), ≤ ``hi``."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'a whole' if kind is int else 'a'} number") from None
        bad = not math.isfinite(v) or (lo is not None and (v <= lo if above else v < lo)) or (hi is not None and v > hi)
        if bad:
            rng = "" if lo is None else (f" > {lo:g}" if above else f" ≥ {lo:g}")
            rng += "" if hi is None else f" and ≤ {hi:g}" if kind is float else f" and ≤ {hi}"
            raise argparse.ArgumentTypeError(f"{text!r}: must be {'a whole' if kind is int else 'a finite'} number{rng}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


@dataclass(frozen=True)
class _Given:
    """An option's text, not yet read (:class:`_Later`)."""

    kind: object  # the argparse ``type`` that reads it
    text: str


class _Later:
    """An argparse ``type`` that keeps the text, read by :func:`_method_settings` only once the
    option is known to apply to the ``--method`` given: a value read first (`--max-iter x` with
    the default method) made a user fix it only to learn that the option does not apply."""

    def __init__(self, kind) -> None:
        self.kind = kind

    def __call__(self, text: str) -> _Given:
        return _Given(self.kind, text)


def _method_settings(args, options) -> dict:
    """The searcher's settings: each option of ``options`` ((name, methods it applies to)) given,
    refused where it does not apply to ``args.method``, then read (argparse's usage error)."""
    settings = {"seed": args.seed} if args.method in ("robust", "cmaes") else {}
    for key, methods in options:
        value = getattr(args, key)
        if value is None:
            continue
        if args.method not in methods:
            raise PSMLError(f"--{key.replace('_', '-')} applies to --method {' or '.join(methods)} only",
                            file="<command line>")  # fmt: skip
        if isinstance(value, _Given):
            try:
                value = value.kind(value.text)
            except argparse.ArgumentTypeError as e:
                args.parser.error(f"argument --{key.replace('_', '-')}: {e}")
        settings[key] = value
    return settings


POSITIVE, NONNEGATIVE, FINITE = _number(float, 0, above=True), _number(float, 0), _number(float)
COUNT, POSITIVE_COUNT = _number(int, 0), _number(int, 1)
SEED = _number(int, 0, hi=2**31 - 1)  # what every random generator here takes, seed + k included
# a process each, with its own GL context (≈ 0.3 GB): more than this is a typo, not a machine
WORKERS = _number(int, 1, hi=256)
SUPERSAMPLE = _number(int, 1, hi=8)  # s² times the render: 8 is already 64×
BLOBS = _number(int, 0, hi=10_000)  # synth's noise blobs per label: each is a pass over the image
PORT = _number(int, 0, hi=65535)


def _check_bounds(values: dict[str, float], params, where: str, widen: str = "a --properties file") -> None:
    """``--set`` values must lie in the parameters' own bounds, as properties values must
    (``widen``: where a user can widen them)."""
    for k, v in values.items():
        p = params[k]
        if not p.min <= v <= p.max:
            raise PSMLError(f"--set {k}={v:g} lies outside its bounds [{p.min:g}, {p.max:g}] in {where}",
                            file="<command line>", hint=f"widen {k}.min / {k}.max in {widen}")  # fmt: skip


def _check_names(values: dict[str, float], names, where: str) -> None:
    import difflib

    for k in values:
        if k not in names:
            close = difflib.get_close_matches(k, list(names), 3)
            raise PSMLError(f"--set: {k!r} is not a parameter of {where}", file="<command line>",
                            hint=f"did you mean {', '.join(close)}?" if close else
                            "parameters: " + ", ".join(names))  # fmt: skip


def cmd_check(args) -> int:
    from .psml import load_grammar

    g = load_grammar(args.grammar, args.properties)
    d = g.check()
    for w in d.warnings:
        print(w)
    vis = d.model.visible
    print(f"{args.grammar}: ok: {len(vis)} visible terminal(s), "
          f"{len(d.model.terminals) - len(vis)} void, {len(g.parameters)} parameter(s), "
          f"labels: {', '.join(d.model.labels) or '(none)'}")  # fmt: skip
    return 0


def cmd_derive(args) -> int:
    from .geometry import export
    from .psml import load_grammar

    g = load_grammar(args.grammar, args.properties)
    if g.overlay is not None:  # a misspelt key there changes nothing: say so, as check does
        _warn_unknown_keys(g.overlay, g.parameters.names)
    values = _sets(args.set)
    _check_names(values, g.parameters.names, args.grammar)
    _check_bounds(values, g.parameters, args.grammar)
    model = g.derive(values)
    params = g.parameters.with_values(values) if values else g.parameters
    doc = {
        "parameters": [p.as_dict() for p in params.params],
        "terminals": [t.as_dict() for t in model.visible],
    }
    if args.json:
        from .io import write_json_atomic

        write_json_atomic(args.json, doc)
    if args.out:
        export(model, args.out)
        print(f"model → {args.out} ({len(model.visible)} visible terminals)", file=sys.stderr)  # stdout: the JSON
    if not args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
    return 0


def _scene_and_theta(args):
    from .scene import load_scene

    scene = load_scene(args.scene)
    values = _sets(args.set)
    _check_names(values, scene.parameters.names, str(scene.path))
    layer = scene.grammar.overlay  # the scene's own properties file, which a scene's bounds come from last
    _check_bounds(values, scene.parameters, str(scene.path), f"{layer.file} (the scene's properties)" if layer is not None
                  else "the properties file the grammar's useattributes reads")  # fmt: skip
    theta = scene.parameters.with_values(values).values
    return scene, theta


def cmd_render(args) -> int:
    from .fit import objective_for, write_render

    scene, theta = _scene_and_theta(args)
    obj = objective_for(scene)
    _, rep = write_render(scene, obj, theta, Path(args.out))
    print(f"Energy {rep.total:.1f} (" + ", ".join(f"{k} {v:.1f}" for k, v in rep.per_label.items())
          + f") → {args.out}")  # fmt: skip
    return 0


class CtrlCStops:
    """While open, the first Ctrl-C asks a fit to stop at its next iteration (``is_set``), so
    the fit so far is written; a second one aborts as Ctrl-C does elsewhere. Only where Python
    handles SIGINT itself (not in a background job, which ignores it) and on the main thread."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._previous = None

    def is_set(self) -> bool:
        return self.event.is_set()

    def _handle(self, signum, frame) -> None:  # no printing here: the handler may interrupt a write
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()

    def __enter__(self) -> CtrlCStops:
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # fmt: skip
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def cmd_fit(args) -> int:
    from .fit import fit, objective_for, write_fit

    scene, theta = _scene_and_theta(args)
    try:
        obj = objective_for(scene, fit_view=args.fit_view and args.fit_view.split(","))
    except ValueError as e:
        raise PSMLError(f"--fit-view: {e}", file="<command line>") from None
    settings = _method_settings(args, (("gamma", ("gd",)), ("eps", ("gd",)), ("gradient", ("gd",)),
                                       ("max_iter", ("gd", "lbfgs")), ("sweeps", ("robust", "cmaes")),
                                       ("supersample", ("gd", "lbfgs"))))  # fmt: skip
    if settings.get("supersample", 1) > 1:
        if args.gradient == "fd":
            raise PSMLError("--supersample applies to the exact gradient, not to --gradient fd",
                            file="<command line>")  # fmt: skip
        try:
            obj.check_supersample(settings["supersample"])
        except ValueError as e:
            raise PSMLError(f"--supersample: {e}", file="<command line>") from None
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(desc=f"fit {args.method}", unit="it", file=sys.stderr)

    def on_iteration(step):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(E=f"{step.energy * obj.npix:.4g}", renders=step.renders)

    try:
        with CtrlCStops() as ctrl_c:
            result = fit(scene, args.method, theta0=theta, objective=obj, on_iteration=on_iteration,
                         should_stop=ctrl_c.is_set, workers=args.workers, **settings)  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    doc = write_fit(scene, obj, result, args.out)
    if ctrl_c.is_set():
        print(f"stopped by Ctrl-C after {doc['iterations']} iterations: Energy {doc['initial_energy']:.1f} → "
              f"{doc['energy']:.1f}, the fit so far → {args.out} (result.json: \"stopped\": true)",
              file=sys.stderr)  # fmt: skip
        return 130
    if not args.quiet:
        print(
            f"{args.method}: Energy {doc['initial_energy']:.1f} → {doc['energy']:.1f} in "
            f"{doc['iterations']} iterations, {doc['renders']} renders, {doc['seconds']:.1f} s"
        )
        if doc["supersample"] > 1:  # what it descended, as energy.csv and the history hold it
            s, hist = doc["supersample"], doc["history"]
            print(f"descended the area-weighted E at {s} × {s}: {hist[0]['energy']:.1f} → {hist[-1]['energy']:.1f} "
                  f"(energy.csv, result.json's history)")  # fmt: skip
        if "views" in doc:
            print("per view: " + ", ".join(f"{k} E {v['energy']:.1f}" for k, v in doc["views"].items()))
        truth = doc.get("truth") or {}
        if "error_pct" in truth:
            worst = max(truth["error_pct"], key=truth["error_pct"].get)
            print(
                f"worst parameter error {truth['error_pct'][worst]:.2f} % ({worst}); "
                f"pixel accuracy {truth.get('pixel_accuracy', float('nan')):.4f}"
            )
        print(f"results → {args.out}")
    return 0


def cmd_fit_many(args) -> int:
    from collections import Counter

    from .cluster import Interrupted, engine, fit_many, table

    paths = []
    for text in args.scenes:
        p = Path(text)
        p = p / "scene.toml" if p.is_dir() else p
        if not p.is_file():
            raise ValueError(f"{text}: no such scene (give a scene.toml or its folder)")
        paths.append(p.resolve())
    settings = _method_settings(args, (("max_iter", ("gd", "lbfgs")),))
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), desc=f"fit-many {args.method}", unit="scene", file=sys.stderr)

    def on_done(name: str, row: dict) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{name}: {row['status']}")
        if row["status"] == "failed":
            print(f"{name}: failed: {row['error']}", file=sys.stderr)

    try:
        with engine(args.scheduler, args.workers) as client:
            doc = fit_many(paths, Path(args.out), client, method=args.method, settings=settings, force=args.force,
                           on_done=on_done)  # fmt: skip
    except Interrupted as e:
        count = Counter(r["status"] for r in e.doc["scenes"].values())
        others = "".join(f", {count[k]} {k}" for k in ("skipped", "failed") if count[k])
        print(f"interrupted: {count['done']} of {len(paths)} scenes fitted{others}, {count['interrupted']} cancelled "
              f"(rows in {Path(args.out) / 'summary.json'}); the same command again skips the finished ones",
              file=sys.stderr)  # fmt: skip
        return 130
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        print(table(doc))
        print(f"{len(paths)} scenes on {doc['workers']} workers in {doc['wall_seconds']:.1f} s; "
              f"{doc['failed']} failed → {Path(args.out) / 'summary.json'}")  # fmt: skip
    return 1 if doc["failed"] else 0


def cmd_synth(args) -> int:
    from .camera import camera_from_dict
    from .io import read_toml
    from .psml import read_properties
    from .scene import VIEW_NAME_RULE, is_view_name
    from .synth import Noise, synthesize

    views, named = [], []
    for path in args.camera:  # one view per camera file; two or more make a multi-view scene
        cam_doc = read_toml(path, "camera")
        table = cam_doc.get("camera", cam_doc)
        if not isinstance(table, dict):
            raise PSMLError("[camera] must be a table", file=path)
        name = cam_doc.get("name", table.pop("name", Path(path).stem))
        if not isinstance(name, str):
            raise PSMLError(f"the view's name must be a string, not {name!r}", file=path,
                            hint='write name = "front", say')  # fmt: skip
        view = {k: v for k, v in table.items() if k != "name"}
        camera_from_dict(view, file=str(path))  # checked here, so a mistake names this file, not the scene made
        if len(args.camera) > 1:  # the rule load_scene holds the scene's views to, or the scene made is unreadable
            if not is_view_name(name):
                raise PSMLError(f"the view's name {name!r} (the file's stem, or its name key) is not one a scene "
                                f"takes ({VIEW_NAME_RULE}): rename the file or write name = \"front\", say, in it",
                                file=path)  # fmt: skip
            if (other := next((p for n, p in named if n.lower() == name.lower()), None)) is not None:
                raise PSMLError(f"views need different, non-empty names: {name!r} is {other}'s too (ignoring case); "
                                'give one of them a name key of its own (name = "left", say)', file=path)  # fmt: skip
            named.append((name, path))
        views.append((name, view))
    table = views[0][1] if len(views) == 1 else views
    truth_p = read_properties(args.truth)
    from .psml import load_grammar

    names = load_grammar(args.grammar).parameters.names
    _warn_unknown_keys(truth_p, names)
    truth = {n: truth_p.number(n) for n in names if n in truth_p}
    init = None
    if args.init:
        ip = read_properties(args.init)
        _warn_unknown_keys(ip, names)
        init = {n: ip.number(n) for n in names if n in ip}
    noise = Noise(shift=args.shift, morph=args.morph, blobs=args.blobs, blob_radius=args.blob_radius)
    path = synthesize(args.grammar, truth, table, args.out, init=init, blur_sigma=args.blur,
                      noise=noise, seed=args.seed)  # fmt: skip
    print(f"scene → {path}")
    return 0


def _warn_unknown_keys(layer, names) -> None:
    """A warning on stderr at each key of a properties layer, truth or starting-guess file that
    names no parameter the grammar reads at its defaults: its value is not used (a misspelt name
    was dropped silently). Not an error: one properties file may serve two grammars
    (artdeco.properties holds artdeco_groups.psml's side bays too), and a parameter read only in
    a branch the defaults do not take is not one of θg."""
    from .psml.grammar import unused_keys

    for w in unused_keys(layer, names):
        print(w, file=sys.stderr)


def register(sub) -> None:
    """Add the pipeline's sub-commands to ``sub`` (an argparse sub-parser group)."""
    from .optimize import DEFAULT_METHOD, METHODS
    from .optimize.gd import GRADIENTS

    c = sub.add_parser("check", help="parse and derive a grammar once; print diagnostics")
    c.add_argument("grammar", help="a .psml grammar file")
    c.add_argument("--properties", help="a properties layer read before the grammar's own")
    c.set_defaults(func=cmd_check)

    c = sub.add_parser("derive", help="build the model; JSON of parameters and terminals")
    c.add_argument("grammar", help="a .psml grammar file")
    c.add_argument("--properties", help="a properties layer read before the grammar's own")
    c.add_argument("--set", action="append", metavar="K=V", type=_set_pair,
                   help="set a parameter (its full name, as check lists them) to a number")  # fmt: skip
    c.add_argument("--json", metavar="F", help="write the JSON here instead of stdout")
    c.add_argument("--out", metavar="MODEL.glb", help="export the model (.glb, .obj, .ply, .stl) too")
    c.set_defaults(func=cmd_derive)

    c = sub.add_parser("render", help="label masks, overlay and energy of a scene at θ")
    c.add_argument("scene", help="a scene folder, or its scene.toml")
    c.add_argument("--set", action="append", metavar="K=V", type=_set_pair,
                   help="set a parameter (its full name) instead of the scene's θ0")  # fmt: skip
    c.add_argument("--out", required=True, metavar="DIR", help="the folder to write the result set into")
    c.set_defaults(func=cmd_render)

    c = sub.add_parser("fit", help="estimate θg for a scene")
    c.add_argument("scene", help="a scene folder, or its scene.toml")
    c.add_argument(
        "--method",
        default=DEFAULT_METHOD,
        choices=METHODS,
        help="robust (default): coarse-to-fine CMA-ES with restarts and a local pattern "
        "search; cmaes: the same without restarts; gd: the paper's gradient descent (on the "
        "exact gradient); lbfgs: L-BFGS-B on the exact gradient (local)",
    )
    c.add_argument("--set", action="append", metavar="K=V", type=_set_pair, help="override θ0")
    c.add_argument("--seed", type=SEED, default=0, help="robust / cmaes random seed (default 0)")
    c.add_argument("--gamma", type=_Later(POSITIVE), help="gd step factor γ")
    c.add_argument("--eps", type=_Later(NONNEGATIVE), help="gd stop when |ΔE| per pixel < ε")
    c.add_argument("--max-iter", dest="max_iter", type=_Later(POSITIVE_COUNT),
                   help="gd / lbfgs iteration limit (with --fit-view: per phase, of 4)")
    c.add_argument("--sweeps", type=_Later(COUNT), help="robust / cmaes: coordinate sweeps over every parameter's "
                   "whole range before CMA-ES (jumps repeat counts into their basin; default 0)")  # fmt: skip
    c.add_argument("--gradient", choices=GRADIENTS,
                   help="gd's gradient: exact (default; the boundary integral, one render a step) or "
                   "fd (the paper's one-sided differences, M + 1 renders a step)")  # fmt: skip
    c.add_argument("--supersample", type=_Later(SUPERSAMPLE), metavar="S",
                   help="gd / lbfgs: the exact gradient of the area-weighted energy, rendered at S × S the "
                   "resolution (S in 1..8, default 1; ≈ S² × a render's cost, closer to the continuous "
                   "gradient)")  # fmt: skip
    c.add_argument("--workers", type=WORKERS, default=1,
                   help="processes evaluating gradient perturbations / CMA-ES generations side by side")
    c.add_argument("--fit-view", dest="fit_view", nargs="?", const="yaw,pitch", metavar="NAMES",
                   help="estimate the view θv too, near the scene's camera: the orbit yaw,pitch (the "
                   "default), and distance or yfov on request (hold a size fixed to anchor the "
                   "scale; in a multi-view scene the first view's distance and yfov anchor it); "
                   "writes DIR/camera.toml (per view: DIR/NAME/camera.toml)")  # fmt: skip
    c.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    c.add_argument("--out", required=True, metavar="DIR")
    c.set_defaults(func=cmd_fit, parser=c)

    c = sub.add_parser("synth", help="make a synthetic scene from a truth θg and a camera")
    c.add_argument("grammar")
    c.add_argument("--truth", required=True, metavar="P", help="properties file with the truth θg")
    c.add_argument("--camera", required=True, action="append", metavar="CAM.toml",
                   help="a [camera] table; repeat it for a multi-view scene (each view named by the "
                   "file's stem, or by a name key in the file)")  # fmt: skip
    c.add_argument("--init", metavar="P", help="θ0 (default: the truth moved randomly)")
    c.add_argument("--blur", type=NONNEGATIVE, default=3.0, help="blur_sigma written to the scene")
    c.add_argument("--seed", type=SEED, default=0,
                   help="seed of the photo's shading, the labelling noise and θ0 (default 0)")
    c.add_argument("--shift", type=NONNEGATIVE, default=3.0, help="labelling noise: max shift (px)")
    c.add_argument("--morph", type=COUNT, default=3, help="labelling noise: erode/dilate radius")
    c.add_argument("--blobs", type=BLOBS, default=4,
                   help="labelling noise: wrong blobs per label")
    c.add_argument("--blob-radius", dest="blob_radius", type=POSITIVE, default=10.0)
    c.add_argument("--out", required=True, metavar="DIR")
    c.set_defaults(func=cmd_synth)

    c = sub.add_parser("fit-many", help="fit many scenes on Dask (a local cluster, or a scheduler by address)")
    c.add_argument("scenes", nargs="+", metavar="SCENE", help="scene files or folders")
    c.add_argument("--out", required=True, metavar="DIR", help="results in DIR/<scene-name>/, DIR/summary.json")
    c.add_argument("--method", default=DEFAULT_METHOD, choices=METHODS)
    c.add_argument("--seed", type=SEED, default=0, help="robust / cmaes random seed, the same for every scene "
                   "(default 0)")  # fmt: skip
    c.add_argument("--max-iter", dest="max_iter", type=_Later(POSITIVE_COUNT), help="gd / lbfgs iteration limit")
    c.add_argument("--scheduler", metavar="tcp://HOST:8786", help="a running Dask scheduler (default: a local "
                   "cluster of --workers processes, started and closed here)")  # fmt: skip
    c.add_argument("--workers", type=WORKERS, help="local worker processes (default: one per core)")
    c.add_argument("--force", action="store_true", help="fit again scenes that already have a result.json")
    c.add_argument("--quiet", action="store_true", help="no progress bar or table")
    c.set_defaults(func=cmd_fit_many, parser=c)

    learning_cli.register(sub)
    register_serve(sub)


__all__ = ["DEFAULT_SCENE", "register"]


def cmd_serve(args) -> int:
    from .viewer import serve

    serve(args.scene or DEFAULT_SCENE, host=args.host, port=args.port, root=args.root,
          allow_origins=tuple(args.allow_origin or ()))  # fmt: skip
    return 0


def _origin_option(text: str) -> str:
    from .viewer.guard import _origin

    try:
        _origin(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def register_serve(sub) -> None:
    c = sub.add_parser("serve", help="the browser workbench (default scene: datasets/three_blocks)")
    c.add_argument("scene", nargs="?")
    c.add_argument("--host", default="127.0.0.1",
                   help="bind address (default 127.0.0.1, this machine only; any other address "
                        "requires the secret token printed in the URL)")  # fmt: skip
    c.add_argument("--port", type=PORT, default=8080, help="port (default 8080; a busy port is an error)")
    c.add_argument("--root", metavar="DIR",
                   help="Save and Export write only inside this folder (default: the current folder)")
    c.add_argument("--allow-origin", dest="allow_origin", action="append", metavar="URL", type=_origin_option,
                   help="another page origin allowed to drive the server, e.g. http://myhost:8080 "
                        "(repeatable)")  # fmt: skip
    c.set_defaults(func=cmd_serve)
