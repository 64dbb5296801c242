"""The project's error types (no dependencies, so every module may raise them)."""


class UsageError(ValueError):
    """A bad flag, preset, path or file: the command line reports it in one line and exits 2.
    Its message starts with the name of the field (flag, file field) at fault."""


class Interrupted(Exception):
    """A run was stopped by SIGINT or SIGTERM (:mod:`dpdjax.signals`).

    Attributes:
      signum: the signal's number (exit status 128 + signum).
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum
