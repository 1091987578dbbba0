"""``workbench`` command line: a thin layer over the Python API (see DESIGN.md).

The sub-commands live in :mod:`workbench.commands` (the pipeline) and :mod:`workbench.bench_cli`
(the benchmarks); this module builds the parser and turns every expected error into one line.
"""

from __future__ import annotations

import argparse
import sys

from . import bench_cli, commands
from .psml import PSMLError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="workbench",
        description="PSML shape-grammar workbench: derive, render, score and fit a grammar to "
                    "one photograph.",
    )  # fmt: skip
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    commands.register(sub)
    bench_cli.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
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
