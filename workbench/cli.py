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


def _stdout_gone() -> bool:
    """Whether stdout's reader has closed its end (a pipe polls as broken then)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))
    except (OSError, ValueError, AttributeError):  # no poll, or no real stdout
        return False


# the commands whose --out is a folder of result sets (derive's is a model file)
WRITES_A_FOLDER = frozenset({"cmd_render", "cmd_fit", "cmd_fit_many", "cmd_synth", "cmd_classify", "cmd_parse"})


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        if getattr(args, "out", None) and args.func.__name__ in WRITES_A_FOLDER:
            from .io import check_out

            check_out(args.out)  # now, not after a fit of minutes
        return int(args.func(args) or 0)
    except PSMLError as e:
        print(f"error: {e}" if e.line is None else str(e), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        writes = getattr(args, "out", None) and args.func.__name__ in WRITES_A_FOLDER
        print("interrupted" + (" (a result set not yet finished was not written; an earlier one is as it was)"
                               if writes else ""), file=sys.stderr)  # fmt: skip
        return 130
    except BrokenPipeError as e:  # `workbench derive … | head`: the reader has what it wanted
        if _stdout_gone():  # end quietly, the exit's own flush of stdout too
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
