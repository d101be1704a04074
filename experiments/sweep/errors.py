"""The sweep's one error type."""


class SweepError(ValueError):
    """Bad input: the message names the problem; the command exits with status 2."""
