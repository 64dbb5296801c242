"""Clean stops on SIGINT (Ctrl-C) and SIGTERM.

Inside :func:`interruptible`, either signal raises :class:`~dpdjax.errors.Interrupted` in the
main thread, so a command can report where it stopped and exit 128 + signum without a
traceback. Work that must not be cut in half (writing a checkpoint and its metrics row) runs
inside ``guard.critical()``: a signal that arrives there is held until the section ends.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator, Optional

from dpdjax.errors import Interrupted

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Guard:
    """Turns the signals into :class:`Interrupted`, deferred inside :meth:`critical`."""

    def __init__(self):
        self._depth = 0
        self._pending: Optional[int] = None

    def handler(self, signum, frame):
        if self._depth:
            self._pending = signum
            return
        raise Interrupted(signum)

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """A section no signal cuts: one that arrives is raised when the section ends."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if not self._depth and self._pending is not None:
                signum, self._pending = self._pending, None
                raise Interrupted(signum)


@contextlib.contextmanager
def interruptible() -> Iterator[Guard]:
    """Install the handlers for the duration of the block (the previous ones are restored).
    Outside the main thread signals cannot be caught; the guard then only defers nothing."""
    guard = Guard()
    if threading.current_thread() is not threading.main_thread():
        yield guard
        return
    previous = {s: signal.signal(s, guard.handler) for s in SIGNALS}
    try:
        yield guard
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def exit_status(signum: int) -> int:
    """The shell's status for a command ended by ``signum``: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name
