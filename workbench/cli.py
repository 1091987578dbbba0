"""``workbench`` command line: a thin layer over the Python API (see DESIGN.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .psml import PSMLError

DEFAULT_SCENE = Path(__file__).resolve().parent.parent / "datasets" / "three_blocks" / "scene.toml"


def _sets(pairs: list[str] | None) -> dict[str, float]:
    out = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[key.strip()] = float(value)
        except ValueError:
            raise PSMLError(f"--set {item!r}: expected NAME=NUMBER, e.g. building.width=10",
                            file="<command line>") from None  # fmt: skip
    return out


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
    d = g.derivation()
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
    values = _sets(args.set)
    _check_names(values, g.parameters.names, args.grammar)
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
    if not args.json:
        print(json.dumps(doc, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="workbench",
        description="PSML shape-grammar workbench: derive, render, score and fit a grammar to "
                    "one photograph.",
    )  # fmt: skip
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("check", help="parse and derive a grammar once; print diagnostics")
    c.add_argument("grammar")
    c.add_argument("--properties", help="a properties layer read before the grammar's own")
    c.set_defaults(func=cmd_check)

    c = sub.add_parser("derive", help="build the model; JSON of parameters and terminals")
    c.add_argument("grammar")
    c.add_argument("--properties")
    c.add_argument("--set", action="append", metavar="K=V", help="set a parameter (full name)")
    c.add_argument("--json", metavar="F", help="write the JSON here instead of stdout")
    c.add_argument("--out", metavar="MODEL.glb", help="export the model (.glb, .obj, .ply, .stl)")
    c.set_defaults(func=cmd_derive)

    for register in _EXTRA:
        register(sub)
    return p


_EXTRA: list = []  # later modules add their sub-commands here (render, fit, synth, serve, bench)


def main(argv: list[str] | None = None) -> int:
    from . import bench_cli, commands  # noqa: F401  (register the pipeline and benchmark commands)

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except PSMLError as e:
        print(f"error: {e}" if e.line is None else str(e), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
