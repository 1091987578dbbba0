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


class Parser(argparse.ArgumentParser):
    """argparse, with a usage error said first: its own usage block (six lines for ``fit``) came
    before it and buried the one line that matters. Sub-commands' parsers are of this class too."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n{self.format_usage()}(`{self.prog} --help` explains "
                     "every option)\n")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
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


def _check_outputs(args: argparse.Namespace) -> None:
    """Every output path the command will write, checked before it starts: a file written after
    minutes of training (``--save``, ``bench artdeco``'s ``--json``) must not fail only then."""
    from .io import check_file_out, check_out

    name = args.func.__name__
    if getattr(args, "out", None) and name in WRITES_A_FOLDER | {"cmd_artdeco"}:
        check_out(args.out)  # artdeco's --out: a folder of side-by-side images
    for option in ("json", "save") + (("out",) if name == "cmd_derive" else ()):
        if getattr(args, option, None):
            check_file_out(getattr(args, option), f"--{option}")


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parse_args``, except that an option a sub-command does not know is reported with that
    sub-command's usage and the nearest option it has (argparse reports it at the top level)."""
    args, extra = parser.parse_known_args(argv)
    if not extra:
        return args
    argv = list(sys.argv[1:] if argv is None else argv)
    where = argv.index(extra[0]) if extra[0] in argv else len(argv)
    # the deepest (sub-)command named before the first unknown token: its mistake
    owner, at = parser, -1
    while True:
        action = next((a for a in owner._actions if isinstance(a, argparse._SubParsersAction)), None)
        name = getattr(args, action.dest, None) if action is not None else None
        if name not in (action.choices if action is not None else ()) or name not in argv[at + 1:where]:
            break
        owner, at = action.choices[name], argv.index(name, at + 1)
    owner.error(f"unrecognized arguments: {' '.join(extra)}" + _nearest(extra[0], owner))


def _nearest(token: str, parser: argparse.ArgumentParser) -> str:
    """" (did you mean --X?)" for a misspelt option of ``parser``, or ""."""
    import difflib

    if not token.startswith("-"):
        return ""
    known = {o.lstrip("-"): o for a in parser._actions for o in a.option_strings if o.startswith("--")}
    near = difflib.get_close_matches(token.split("=")[0].lstrip("-"), list(known), n=1, cutoff=0.75)
    return f" (did you mean {known[near[0]]}?)" if near else ""


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = _parse(parser, argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        _check_outputs(args)  # now, not after a fit of minutes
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
