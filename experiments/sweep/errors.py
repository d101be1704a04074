"""The sweep's one error type, and how a command line reports it."""

from __future__ import annotations

import functools
import sys


class SweepError(ValueError):
    """Bad input: the message names the problem; the command exits with status 2."""


def command(main):
    """A command line's ``main(argv)``: a SweepError (bad input) anywhere in it ends in one
    ``error:`` line on stderr and exit status 2, never a traceback."""

    @functools.wraps(main)
    def wrapped(argv=None):
        try:
            return main(argv)
        except SweepError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2

    return wrapped
