"""``workbench bench [speed|suite|scaling|paint|artdeco]``: the benchmark commands (tables printed, JSON on request)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .commands import DEFAULT_SCENE, FINITE, NONNEGATIVE, POSITIVE_COUNT, SEED, WORKERS

DATASETS = DEFAULT_SCENE.parents[1]


def _scene_files(names: list[str], default: list[Path]) -> list[Path]:
    out = []
    for n in names:
        p = Path(n)
        if not p.exists() and (DATASETS / n).is_dir():
            p = DATASETS / n  # a dataset folder's name
        out.append(p / "scene.toml" if p.is_dir() else p)
    for p in out:
        if not p.is_file():
            raise ValueError(f"{p}: no such scene (give a scene.toml, its folder, or a name in {DATASETS})")
    return out or default


def _write(doc: dict, path: str | None) -> None:
    from .io import write_json_atomic

    if path:
        write_json_atomic(path, doc)
        print(f"→ {path}")


def cmd_speed(args) -> int:
    from . import bench

    doc = bench.run(_scene_files(args.scenes, sorted(DATASETS.glob("*/scene.toml"))), n=args.repeat)
    print(bench.table(doc))
    _write(doc, args.json)
    return 0


def cmd_suite(args) -> int:
    from . import suite

    paths = _scene_files(args.scenes, [DATASETS / n / "scene.toml" for n in suite.SUITE_SCENES])
    doc = suite.run({p.parent.name: p for p in paths}, trials=args.trials, methods=tuple(args.methods.split(",")),
                    seed=args.seed, workers=args.workers, speed_repeat=args.repeat,
                    fit_view=tuple(args.fit_view.split(",")) if args.fit_view else (),
                    view_offset=args.view_offset, scheduler=args.scheduler)  # fmt: skip
    print(suite.table(doc))
    _write(doc, args.json)
    return 0


def cmd_scaling(args) -> int:
    from . import bench

    (path,) = _scene_files([args.scene], [])
    doc = bench.scaling(path, n=args.repeat)
    print(bench.scaling_tables(doc))
    _write(doc, args.json)
    return 0


def cmd_paint(args) -> int:
    from . import paint_bench

    doc = paint_bench.run(_scene_files(args.scenes, [DATASETS / "facade" / "scene.toml"]), args.strokes, args.classifier)
    print(paint_bench.table(doc))
    _write(doc, args.json)
    return 0


def cmd_artdeco(args) -> int:
    from . import artdeco, artdeco_bench

    data = Path(args.data) if args.data else artdeco.default_data()
    if data is None or not (data / "images").is_dir():
        raise ValueError(f"{args.data or '../shared/datasets/artdeco'}: no Art-deco dataset here (expected "
                         "images/facade_N.png and labels/facade_N.png); pass --data DIR")  # fmt: skip
    doc = artdeco_bench.run(data, args.split, workers=args.workers, out=Path(args.out), limit=args.limit,
                            yaw=args.yaw, pitch=args.pitch, quick=args.quick, scheduler=args.scheduler,
                            classifier=args.classifier, skip=tuple(args.skip), cv5=args.cv5,
                            grammar=args.grammar or artdeco.GRAMMAR)  # fmt: skip
    print(artdeco_bench.table(doc))
    _write(doc, args.json)
    return 0


def _artdeco_classifier(text: str) -> str:
    if text in ("autocontext", "forest") or text.endswith(".joblib"):
        return text
    raise argparse.ArgumentTypeError(f"{text}: autocontext, forest, or a FILE.joblib stored by "
                                     "`workbench classify --dataset DIR --save FILE`")  # fmt: skip


def _variants(text: str) -> tuple[str, ...]:
    from .artdeco_bench import OPTIONAL

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in OPTIONAL]
    if bad:
        raise argparse.ArgumentTypeError(f"{', '.join(bad)}: only {', '.join(OPTIONAL)} can be skipped")
    return names


def register(sub) -> None:
    """Add ``workbench bench`` and its sub-commands to ``sub``."""
    b = sub.add_parser("bench", help="benchmarks: speed (default), suite, scaling, paint, artdeco")
    b.set_defaults(func=cmd_speed, scenes=[], repeat=30, json=None)
    bs = b.add_subparsers(dest="bench_command", metavar="{speed,suite,scaling,paint,artdeco}")

    c = bs.add_parser("speed", help="ms per derive / render / energy per scene, beside the paper's way")
    c.add_argument("scenes", nargs="*", help="scene files, folders or dataset names (default: datasets/*)")
    c.add_argument("--repeat", type=POSITIVE_COUNT, default=30)
    c.add_argument("--json", metavar="F")
    c.set_defaults(func=cmd_speed)

    c = bs.add_parser("suite", help="success rate, error, time and renders per fit from random starts")
    c.add_argument("scenes", nargs="*", help="scenes with truth (default: " + ", ".join(
        __import__("workbench.suite").suite.SUITE_SCENES) + ")")  # fmt: skip
    c.add_argument("--trials", type=POSITIVE_COUNT, default=20, help="starts per scene (default 20)")
    c.add_argument("--methods", default="robust,gd,gd-fd", help="first is reported under 'scenes', the rest "
                   "under 'baseline' (default robust,gd,gd-fd: gd on the exact gradient, gd-fd on the "
                   "paper's one-sided differences; lbfgs and cmaes too)")  # fmt: skip
    c.add_argument("--seed", type=SEED, default=0)
    c.add_argument("--workers", type=WORKERS, help="trials run side by side (default: cores, at most 4)")
    c.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run the trials on this Dask scheduler's workers "
                   "(default: a local cluster of --workers processes)")  # fmt: skip
    c.add_argument("--repeat", type=POSITIVE_COUNT, default=20, help="calls per speed measurement")
    c.add_argument("--fit-view", dest="fit_view", nargs="?", const="yaw,pitch", metavar="NAMES",
                   help="start each trial from a wrong camera and estimate these view parameters too")  # fmt: skip
    c.add_argument("--view-offset", dest="view_offset", type=NONNEGATIVE, default=3.0, metavar="D",
                   help="with --fit-view: the wrong camera is up to D° (orbit, yfov) and D %% (distance) off")  # fmt: skip
    c.add_argument("--json", metavar="F")
    c.set_defaults(func=cmd_suite)

    c = bs.add_parser("scaling", help="cost vs image size (160×120…1280×960) and terminal count")
    c.add_argument("scene", nargs="?", default="facade", help="a facade-grammar scene (default: facade)")
    c.add_argument("--repeat", type=POSITIVE_COUNT, default=10)
    c.add_argument("--json", metavar="F")
    c.set_defaults(func=cmd_scaling)


    c = bs.add_parser("paint", help="ms from a painted stroke to the new energy (the Paint tab's loop)")
    c.add_argument("scenes", nargs="*", help="scenes with truth labels (default: facade, 640×480)")
    c.add_argument("--strokes", type=POSITIVE_COUNT, default=12)
    c.add_argument("--classifier", choices=("forest", "gmm"), default="forest")
    c.add_argument("--json", metavar="F")
    c.set_defaults(func=cmd_paint)

    c = bs.add_parser("artdeco", help="classifier and grammar fits on the real Art-deco facades vs truth")
    c.add_argument("--data", metavar="DIR", help="the dataset (default: ../shared/datasets/artdeco)")
    c.add_argument("--split", choices=("test", "train"), default="test",
                   help="test: facades 50–79 (default); train: 1–49 (in-sample)")
    c.add_argument("--limit", type=POSITIVE_COUNT, help="only the first N facades of the split")
    c.add_argument("--workers", type=WORKERS, default=2, help="facades fitted side by side")
    c.add_argument("--scheduler", metavar="tcp://HOST:8786", help="fit on this Dask scheduler's workers "
                   "(default: a local cluster of --workers processes)")  # fmt: skip
    c.add_argument("--yaw", type=FINITE, default=30.0, help="perspective variant: camera yaw (degrees)")
    c.add_argument("--pitch", type=FINITE, default=10.0, help="perspective variant: camera pitch (degrees)")
    c.add_argument("--quick", action="store_true",
                   help="parse --quick's search: a third of the evaluations at a quarter of the pixels "
                        "(a smoke run; not for reported numbers)")
    c.add_argument("--classifier", type=_artdeco_classifier, default="autocontext", metavar="autocontext|forest|FILE",
                   help="the likelihoods: the auto-context forest (default) or the pixel forest alone, trained "
                        "on 1–49, or a FILE.joblib stored by `workbench classify --dataset DIR --save FILE`")  # fmt: skip
    c.add_argument("--skip", type=_variants, default=(), metavar="oracle,perspective",
                   help="leave these variants out (each costs a fit per facade)")
    c.add_argument("--cv5", action="store_true", help="also a 5-fold cross-validation over every facade "
                   "(classifier, grammar, instances, guided; five trainings)")  # fmt: skip
    c.add_argument("--grammar", metavar="G.psml",
                   help="the facade grammar to fit (default: grammars/artdeco_groups.psml; it must read "
                        "facade.width and facade.height)")  # fmt: skip
    c.add_argument("--out", default="artdeco_bench", metavar="DIR", help="side-by-side images")
    c.add_argument("--json", metavar="F")
    c.set_defaults(func=cmd_artdeco)

