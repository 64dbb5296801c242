"""Typed command lines (tyro) with one-line errors: bad flags exit with status 2, no traceback."""

from __future__ import annotations

import contextlib
import io
import re
import sys


def parse(cls, argv=None):
    """Parse ``argv`` into the dataclass ``cls`` with tyro.

    On a bad flag or value, prints ``error: <what is wrong>`` on one line to stderr and raises
    SystemExit(2); ``--help`` prints the help and raises SystemExit(0).
    """
    import tyro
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
