"""Typed, bounded command-line arguments shared by every sub-command.

Each helper is an argparse ``type=``: it turns the text into a value or raises
``argparse.ArgumentTypeError`` with the reason, and argparse prints one line naming the option
(``needleshape bench: error: argument -n: 99999999999999999999 is out of range: must be 1 to 10000000``).
Numbers are bounded on both sides, so a typo cannot ask for 1e20 samples or a 1e-12 mm step.

Examples::

    p.add_argument("--trials", type=integer(1, 10_000), default=10)
    p.add_argument("--ds", type=real(1e-3, 10.0), default=0.5)
    p.add_argument("--stale-after", type=real(0.0, 3600.0, lo_open=True))
    p.add_argument("--port", type=port())
    p.add_argument("--serve", type=host_port(default_host="127.0.0.1"))
"""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Callable
from typing import Any

from ..errors import NeedleShapeError

__all__ = ["integer", "real", "port", "host_port", "split_host_port", "checked", "LoadAction"]

_INT = re.compile(r"^[+-]?\d{1,30}$")


def _show(text: str, limit: int = 40) -> str:
    # shortened after escaping: a character outside the BMP escapes to 10 ("\\U0001f600"), so a short
    # input can make a long line
    r = repr(text)
    return r if len(r) <= limit + 2 else r[:limit + 1] + "..." + r[0]


def _num(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def _bound(lo_open: bool, hi_open: bool, lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        if not lo_open and not hi_open:
            return f"from {_num(lo)} to {_num(hi)}"
        return (f"{'more than' if lo_open else 'at least'} {_num(lo)} and "
                f"{'less than' if hi_open else 'at most'} {_num(hi)}")
    if lo is not None:
        return f"{'more than' if lo_open else 'at least'} {_num(lo)}"
    return f"{'less than' if hi_open else 'at most'} {_num(hi)}"


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """A whole number in ``[lo, hi]`` (``None``: unbounded on that side).

    Accepts plain digits only (``12``, not ``1e3`` or ``12.0``): a count is never a float.
    """

    def parse(text: str) -> int:
        t = text.strip()
        if not _INT.match(t):
            raise argparse.ArgumentTypeError(f"{_show(text)} is not a whole number")
        value = int(t)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{_show(text)} is out of range: must be {_bound(False, False, lo, hi)}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its own messages
    return parse


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False) -> Callable[[str], float]:
    """A finite number in ``[lo, hi]`` (``lo_open``/``hi_open``: the bound itself is excluded).

    NaN and infinities are refused always: a bound that NaN slips past is no bound.
    """

    def parse(text: str) -> float:
        if len(text) > 64:
            raise argparse.ArgumentTypeError(f"{_show(text)} is not a number")
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{_show(text)} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{_show(text)} is not a finite number")
        if (lo is not None and (value < lo or (lo_open and value == lo))) or (
                hi is not None and (value > hi or (hi_open and value == hi))):
            raise argparse.ArgumentTypeError(
                f"{_show(text)} is out of range: must be {_bound(lo_open, hi_open, lo, hi)}")
        return value

    parse.__name__ = "number"
    return parse


def port(*, allow_zero: bool = False) -> Callable[[str], int]:
    """A TCP/UDP port 1-65535 (``allow_zero``: 0 asks the system for a free one)."""
    parse = integer(0 if allow_zero else 1, 65535)
    parse.__name__ = "port"
    return parse


def split_host_port(text: str, *, default_port: int | None = None) -> tuple[str, int]:
    """``HOST:PORT`` or ``[IPv6]:PORT`` into (host, port); NeedleShapeError if malformed."""
    t = text.strip()
    if len(t) > 300 or not t:
        raise NeedleShapeError(f"{_show(text)}: expected HOST:PORT")
    if t.startswith("["):
        end = t.find("]")
        if end < 0:
            raise NeedleShapeError(f"{_show(text)}: unclosed '[' in an IPv6 address (expected [ADDR]:PORT)")
        host, rest = t[1:end], t[end + 1:]
        if rest and not rest.startswith(":"):
            raise NeedleShapeError(f"{_show(text)}: expected [ADDR]:PORT")
        port_text = rest[1:] if rest else ""
    else:
        host, sep, port_text = t.rpartition(":")
        if not sep:
            host, port_text = t, ""
        elif ":" in host:
            raise NeedleShapeError(f"{_show(text)}: write an IPv6 address in brackets, e.g. [::1]:8765")
    if not host or any(c.isspace() or c in "/@?#[]" for c in host):
        raise NeedleShapeError(f"{_show(text)}: no valid host (expected HOST:PORT)")
    if not port_text:
        if default_port is None:
            raise NeedleShapeError(f"{_show(text)}: no port (expected HOST:PORT)")
        return host, default_port
    try:
        number = port()(port_text)
    except argparse.ArgumentTypeError as exc:
        raise NeedleShapeError(f"{_show(text)}: port {exc}") from None
    return host, number


def host_port(*, default_port: int | None = None, none: bool = False) -> Callable[[str], tuple[str, int] | None]:
    """``HOST:PORT`` / ``[IPv6]:PORT`` as a (host, port) pair; ``none``: the word 'none' gives None."""

    def parse(text: str):
        if none and text.strip().lower() == "none":
            return None
        try:
            return split_host_port(text, default_port=default_port)
        except NeedleShapeError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = "address"
    return parse


def checked(fn: Callable[[str], Any], name: str = "value") -> Callable[[str], Any]:
    """Wrap a parser that raises NeedleShapeError or ValueError into an argparse ``type=``.

    The text itself is returned on success (e.g. ``checked(parse_url)`` validates a URL up front
    and keeps the string for the command).
    """

    def parse(text: str):
        try:
            fn(text)
        except (NeedleShapeError, ValueError) as exc:
            msg = str(exc)
            raise argparse.ArgumentTypeError(msg if text in msg else f"{_show(text)}: {msg}") from None
        return text

    parse.__name__ = name
    return parse


class LoadAction(argparse.Action):
    """Parse an option with ``loader`` and also keep the file it named, for the output checks.

    ``args.<dest>`` is the loaded value; ``args.<dest>_file`` the path when the text named an
    existing file, else None (a preset name, an inline list). Errors are one line naming the option.
    ``hint(text)`` may return a better message for a text that failed (e.g. a name from another
    command's vocabulary).
    """

    def __init__(self, option_strings, dest, *, loader: Callable[[str], Any], hint: Callable[[str], str | None] | None = None,
                 **kwargs) -> None:
        self.loader, self.hint = loader, hint
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        text = str(values)
        try:
            value = self.loader(text)
        except (NeedleShapeError, ValueError, OSError) as exc:
            better = self.hint(text) if self.hint is not None else None
            parser.error(f"argument {option_string}: {better or exc}")
        setattr(namespace, self.dest, value)
        try:
            is_file = len(text) < 4096 and os.path.isfile(text)
        except (OSError, ValueError):
            is_file = False
        setattr(namespace, f"{self.dest}_file", text if is_file else None)


def add_entry_stiffness(p) -> None:
    """``--entry-stiffness NMM_PER_RAD`` and ``--entry-stiffness-sd`` (the bayesian method's; ``args.entry_stiffness``,
    ``args.entry_stiffness_sd``, None: a rigid hold)."""
    p.add_argument("--entry-stiffness", type=real(0.0, 1e12, lo_open=True), metavar="NMM_PER_RAD",
                   help="bayesian: the guide's rotational stiffness at the insertion point (N mm/rad; `needleshape "
                        "calibrate entry` measures it): the shape takes the base's tilt that a guide which gives "
                        "allows, and tip_radius95_mm its uncertainty (default: a rigid hold)")
    p.add_argument("--entry-stiffness-sd", type=real(0.0, 1e12), metavar="NMM_PER_RAD",
                   help="bayesian: standard deviation of --entry-stiffness, e.g. the calibration's (N mm/rad; default: "
                        "the stiffness itself, known only in its size)")


#: The largest --theta0-sd, deg (needleshape.bayesian.THETA0_SD_MAX_DEG; not imported: --help stays light).
THETA0_SD_MAX_DEG = 20.0


def add_theta0_sd(p) -> None:
    """``--theta0-sd DEG`` (the bayesian method's; ``args.theta0_sd``, None: theta0 known exactly)."""
    p.add_argument("--theta0-sd", type=real(0.0, THETA0_SD_MAX_DEG), metavar="DEG",
                   help="bayesian: how well --theta0 is known, its standard deviation (deg, e.g. the spread of theta0 "
                        "fitted to imaged calibration insertions, as `needleshape fit-theta0` prints it): tip_radius95_mm "
                        "counts the turn it allows (default: theta0 known exactly)")


class Theta0Action(argparse.Action):
    """``--theta0 DEG|THETA0.json``: a number, or the theta0.json of ``fit-theta0 -o`` (its mean; its prediction sd
    becomes the default of ``--theta0-sd``). Sets ``args.theta0``, ``args.theta0_file`` (the file or None) and
    ``args.theta0_file_sd``; a number out of ``bound`` or a bad file is one argparse error."""

    def __init__(self, option_strings, dest, *, bound: float, **kwargs) -> None:
        self.parse = real(-bound, bound)
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        text = str(values)
        try:
            value, path, sd = self.parse(text), None, None
        except argparse.ArgumentTypeError as exc:
            number_like = re.fullmatch(r"\s*[-+0-9.eE]*\s*|\s*[-+]?(nan|inf|infinity)\s*", text, re.IGNORECASE)
            if number_like:
                parser.error(f"argument {option_string}: {exc}")
            from ..tissue import read_theta0_fit

            try:
                value, sd = read_theta0_fit(text)
            except NeedleShapeError as err:
                parser.error(f"argument {option_string}: {err}")
            path = text
        setattr(namespace, self.dest, value)
        setattr(namespace, f"{self.dest}_file", path)
        setattr(namespace, f"{self.dest}_file_sd", sd)


def add_theta0(p, bound_deg: float, help_: str) -> None:
    """``--theta0 DEG|THETA0.json`` (see :class:`Theta0Action`), default 0, and ``--theta0-sd``."""
    p.add_argument("--theta0", action=Theta0Action, bound=bound_deg, default=0.0, metavar="DEG|THETA0.json",
                   help=help_ + "; or the theta0.json of `needleshape fit-theta0 -o DIR`: its mean, and its sd for a new "
                                "insertion as the default of --theta0-sd")
    p.set_defaults(theta0_file=None, theta0_file_sd=None)
    add_theta0_sd(p)


def theta0_options(args) -> dict:
    """The keyword option of ``--theta0-sd`` (empty without it): given, or from a ``--theta0`` file for the method
    with an error bar; a given one is refused for a method without."""
    sd = getattr(args, "theta0_sd", None)
    if sd is None:
        file_sd = getattr(args, "theta0_file_sd", None)
        return {"theta0_sd_deg": file_sd} if file_sd is not None and args.method == "bayesian" else {}
    if args.method != "bayesian":
        raise NeedleShapeError(f"--theta0-sd widens the bayesian method's error bar (tip_radius95_mm); --method "
                               f"{args.method} has none")
    return {"theta0_sd_deg": sd}


#: The largest --error-bar-scale (needleshape.bayesian.ERROR_BAR_SCALE_MAX; not imported: --help stays light).
ERROR_BAR_SCALE_MAX = 100.0


def add_error_bar_scale(p) -> None:
    """``--error-bar-scale SCALE`` (the bayesian method's; ``args.error_bar_scale``, None: 1, as tuned)."""
    p.add_argument("--error-bar-scale", type=real(0.0, ERROR_BAR_SCALE_MAX, lo_open=True), metavar="SCALE",
                   help="bayesian: multiplies the model-form part of tip_radius95_mm (the regimes' residuals and "
                        "spread; not the readings' noise and calibration error), as `needleshape calibrate "
                        "error-bar` fits it to imaged insertions of one's own tissue (default 1: as tuned on the "
                        "accuracy harness)")


def error_bar_options(args) -> dict:
    """The keyword option of ``--error-bar-scale`` (empty without it); refused for a method without an error bar."""
    scale = getattr(args, "error_bar_scale", None)
    if scale is None:
        return {}
    if args.method != "bayesian":
        raise NeedleShapeError(f"--error-bar-scale scales the bayesian method's error bar (tip_radius95_mm); --method "
                               f"{args.method} has none")
    return {"error_bar_scale": scale}


def check_entry_stiffness(args) -> None:
    """Refuse ``--entry-stiffness`` with a method that does not take it, and its sd without it."""
    from ..entry import check_stated

    check_stated(args.method, getattr(args, "entry_stiffness", None), getattr(args, "entry_stiffness_sd", None))


def entry_options(args) -> dict:
    """The keyword options of ``--entry-stiffness`` and ``--entry-stiffness-sd`` (empty for a rigid hold)."""
    if getattr(args, "entry_stiffness", None) is None:
        return {}
    return {"entry_stiffness_nmm_per_rad": args.entry_stiffness,
            "entry_stiffness_sd_nmm_per_rad": getattr(args, "entry_stiffness_sd", None)}
