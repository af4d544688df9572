"""The ``needleshape`` command.

Each sub-command lives in a module of this package that defines ``register(subparsers)``; the
modules are discovered, so adding a command touches no other file (list it in :data:`WORKFLOWS`
to place it in the top-level help). A command's handler raises
:class:`needleshape.errors.NeedleShapeError` (or ``OSError``) on bad input; :func:`main` turns that
into one line on stderr naming the sub-command, and a non-zero exit, never a traceback.

Exit codes (also in ``needleshape --help`` and docs/conventions.md):

- 0: done.
- 2: bad input or usage (one line on stderr says what and where); nothing was written.
- 3: a fit did not converge: the shape was still written, and stderr says why.
- 70: an internal error (a bug): one line on stderr; ``NEEDLESHAPE_DEBUG=1`` shows the traceback.
- 130: interrupted (Ctrl-C); outputs are as they were before the run.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from collections.abc import Sequence

from ..errors import NeedleShapeError

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_NOT_CONVERGED = 3
EXIT_INTERNAL = 70
EXIT_INTERRUPTED = 130

#: The top-level help, grouped by workflow; commands not listed go under "other".
WORKFLOWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("shape from FBG recordings", ("sense", "fit-theta0")),
    ("calibration", ("calibrate",)),
    ("ground truth from camera images", ("camera-calibrate", "extract-needle", "stereo-calibrate",
                                         "extract-needle-stereo")),
    ("live sensing", ("live", "simulate-interrogator", "replay", "bag")),
    ("simulation and evaluation", ("simulate", "evaluate", "demo")),
    ("tools", ("warm-up", "bench", "docs")),
)

EXIT_CODES = (f"exit codes: {EXIT_OK} done; {EXIT_BAD_INPUT} bad input or usage (nothing written); "
              f"{EXIT_NOT_CONVERGED} a fit did not converge (the shape is still written, stderr says why); "
              f"{EXIT_INTERNAL} internal error; {EXIT_INTERRUPTED} interrupted")


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # one line, as for every other error
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {' '.join(message.split())}\n")


class _Formatter(argparse.HelpFormatter):
    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32, width=min(100, _terminal_width()))


class _TopFormatter(_Formatter, argparse.RawDescriptionHelpFormatter):
    """Keeps the grouped command list as written."""


def _terminal_width() -> int:
    try:
        return os.get_terminal_size().columns - 2
    except OSError:
        return 98


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return None


def _grouped(sub: argparse._SubParsersAction) -> str:
    helps = {a.dest: a.help or "" for a in sub._choices_actions}
    listed = {name for _, names in WORKFLOWS for name in names}
    groups = [(title, [n for n in names if n in helps]) for title, names in WORKFLOWS]
    groups.append(("other", sorted(n for n in helps if n not in listed)))
    width = max(len(n) for n in helps) + 2
    lines = []
    for title, names in groups:
        if names:
            lines.append(f"{title}:")
            lines += [f"  {n.ljust(width)}{helps[n]}" for n in names]
            lines.append("")
    return "\n".join(lines)


def _mark_leaves(parser: argparse.ArgumentParser) -> None:
    """Each parser records itself in the namespace, so errors found later name the right command."""
    parser.set_defaults(_parser=parser)
    sub = _subparsers(parser)
    if sub is not None:
        for child in sub.choices.values():
            _mark_leaves(child)


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(
        prog="needleshape", usage="needleshape COMMAND [options]  (needleshape COMMAND --help: its options)",
        formatter_class=_TopFormatter,
        description="Needle shape from FBG curvature measurements: the Lie-group elastic-rod model of\n"
                    "Kim et al., Shape Determination During Needle Insertion With Curvature Measurements.")
    parser.add_argument("--version", action="version", version=f"needleshape {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, help=argparse.SUPPRESS,
                                prog="needleshape")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    parser.epilog = (_grouped(sub) + "\nDocumentation (installed with the package): needleshape docs [TOPIC], e.g. "
                     "`needleshape docs conventions` (frames, signs, units, numbering, outputs).\n" + EXIT_CODES + ".")
    _mark_leaves(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``needleshape`` command; returns the exit code."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    own = getattr(args, "_parser", parser)
    if extra:
        own.error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "handler", None) is None:  # `needleshape` or `needleshape calibrate` alone: its help
        own.print_help()
        return EXIT_OK
    command = own.prog.removeprefix("needleshape ")
    from .._io import install_interrupt_guard, raise_if_interrupted
    from ..warmup import announce_compilation

    install_interrupt_guard()  # a Ctrl-C swallowed on the way (e.g. while numba compiles) still stops the command
    announce_compilation(f"needleshape {command}")  # one line if the kernels must be compiled first
    try:
        code = args.handler(args)
        raise_if_interrupted()
    except NeedleShapeError as exc:
        print(f"needleshape {command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            return _broken_pipe()
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"needleshape {command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"needleshape {command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (MemoryError, RecursionError, ArithmeticError, ValueError, TypeError, KeyError, IndexError,
            AttributeError, RuntimeError) as exc:
        if os.environ.get("NEEDLESHAPE_DEBUG"):
            raise
        print(f"needleshape {command}: internal error: {type(exc).__name__}: {_one_line(exc)} (a bug: please "
              "report it; NEEDLESHAPE_DEBUG=1 shows the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    return int(code or 0)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _broken_pipe() -> int:
    # the reader went away (e.g. `| head`): not an error of ours; silence the flush at exit
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
