"""Typed command lines (tyro) with one-line errors: bad flags exit with status 2, no traceback.

* :func:`parse` reads a frozen dataclass of flags;
* :func:`check_ranges` checks every integer and float flag against its declared range before
  any work starts (a flag without a declared range is a programming error);
* :func:`one_line_errors` turns a :class:`~dpdjax.errors.UsageError` / ``ValueError`` into
  ``error: ...`` and status 2, and a signal (:mod:`dpdjax.signals`) into one line and 128 + signum.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import re
import sys
import typing
from typing import Dict, Iterator, Optional, Tuple

import tyro

from dpdjax.errors import Interrupted, UsageError
from dpdjax.signals import exit_status, interruptible, signal_name

Range = Tuple[Optional[float], Optional[float]]  # inclusive bounds; None: unbounded
INT32_SEED: Range = (0, 2 ** 32 - 1)  # PRNG seeds: unsigned 32-bit


def parse(cls, argv=None):
    """Parse ``argv`` into the dataclass ``cls`` with tyro.

    On a bad flag or value, prints ``error: <what is wrong>`` on one line to stderr and raises
    SystemExit(2); ``--help`` prints the help and raises SystemExit(0).
    """
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            return tyro.cli(cls, args=argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 2
        text = buf.getvalue()
        if code == 0:
            sys.stdout.write(text)
            raise
        print(f"error: {one_line(text)}", file=sys.stderr)
        raise SystemExit(2) from None


def parse_flags(cls, argv=None):
    """:func:`parse` for a command's main: (args, None), or (None, exit status) after an error
    or ``--help``."""
    try:
        return parse(cls, argv), None
    except SystemExit as e:
        return None, int(e.code) if isinstance(e.code, int) else 2


def one_line(panel: str) -> str:
    """Condense tyro's boxed error message into one line."""
    text = panel.split("For full helptext")[0].split("Argument helptext")[0]
    lines = []
    for line in text.splitlines():
        line = re.sub(r"[│|╭╮╰╯]", " ", line).strip().strip("─-+ ").strip()
        if line:
            lines.append(line)
    if len(lines) > 1:
        lines = [lines[0] + ":"] + lines[1:]
    msg = " ".join(lines)
    return re.sub(r"\s+", " ", msg).strip() or "invalid command line"


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line, ``error: argument --flag: ...``, exit 2
    (for the experiment and benchmark commands; the dpdjax commands use :func:`parse`)."""

    def error(self, message):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def ranged(kind: type, lo: Optional[float] = None, hi: Optional[float] = None):
    """An argparse ``type=`` converter for ``kind`` (int or float) within inclusive [lo, hi]:
    a value outside is a one-line error naming the flag before any work starts."""
    what = "an integer" if kind is int else "a number"
    span = (f" in [{lo}, {hi}]" if lo is not None and hi is not None else
            f" >= {lo}" if lo is not None else f" <= {hi}" if hi is not None else "")

    def convert(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}{span}, got {text!r}") from None
        if v != v or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {what}{span}, got {v!r}")
        return v

    convert.__name__ = kind.__name__
    return convert


def run_command(main, argv=None) -> int:
    """Run an experiment or benchmark ``main(argv)`` as a command: a signal stops it with one
    line and status 128 + signum, a bad input with ``error: ...`` and status 2."""
    with interruptible(), one_line_errors() as status:
        code = main() if argv is None else main(argv)
        status.code = code if isinstance(code, int) else 0
    return status.code


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def numeric_fields(cls) -> Dict[str, type]:
    """The integer and float flags of a dataclass of flags: name -> int or float
    (``Optional[int]`` counts as int; bools do not count)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        args = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_origin(t) is typing.Union else [t]
        if len(args) == 1 and args[0] in (int, float):
            out[f.name] = args[0]
    return out


def check_ranges(args, ranges: Dict[str, Range]) -> None:
    """Check every integer and float flag of ``args`` (a dataclass instance) against ``ranges``
    (name -> inclusive (low, high), None for unbounded); None values of optional flags pass.
    Raises UsageError naming the flag. Every numeric flag must have a range."""
    fields = numeric_fields(type(args))
    missing = sorted(set(fields) - set(ranges))
    if missing:
        raise RuntimeError(f"{type(args).__name__}: no declared range for {missing}")
    for name, kind in fields.items():
        v = getattr(args, name)
        if v is None:
            continue
        lo, hi = ranges[name]
        what = "an integer" if kind is int else "a number"
        ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or isinstance(v, int))
              and v == v and (lo is None or v >= lo) and (hi is None or v <= hi))
        if not ok:
            span = (f"in [{lo}, {hi}]" if lo is not None and hi is not None else
                    f">= {lo}" if lo is not None else f"<= {hi}")
            raise UsageError(f"{flag_name(name)}: must be {what} {span}, got {v!r}")


@dataclasses.dataclass
class Status:
    """The exit status a :func:`one_line_errors` block settled on (0 if nothing went wrong)."""

    code: int = 0


@contextlib.contextmanager
def one_line_errors() -> Iterator[Status]:
    """Report a UsageError / ValueError / OSError as ``error: ...`` (status 2) and a signal as
    one line (status 128 + signum), with no traceback; the block's status is in the yielded
    :class:`Status`."""
    status = Status()
    try:
        yield status
    except Interrupted as e:
        print(f"stopped by {signal_name(e.signum)}; nothing was written", file=sys.stderr)
        status.code = exit_status(e.signum)
    except (UsageError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        status.code = 2
