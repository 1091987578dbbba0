"""``workbench`` command line: a thin layer over the Python API (see DESIGN.md).

The sub-commands live in :mod:`workbench.commands` (the pipeline) and :mod:`workbench.bench_cli`
(the benchmarks); this module builds the parser and turns every expected error into one line.
"""

from __future__ import annotations

import argparse
import os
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
        print("interrupted (a result set not yet finished was not written; an earlier one is as it was)",
              file=sys.stderr)  # fmt: skip
        return 130
    except BrokenPipeError:  # `workbench derive … | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush is quiet
        return 0
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
