"""User-facing errors: the CLI prints them as one line and exits non-zero, without a traceback."""


class UserError(Exception):
    """A mistake in what the user asked for (bad path, bad parameter, port in use, ...)."""


class RunFailed(Exception):
    """A run that could not complete (a stage kept crashing, the pipeline stalled): exit code 1."""
