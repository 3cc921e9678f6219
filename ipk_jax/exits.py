"""How a command ends when it cannot go on: one line on stderr and a documented exit status
(the same for `python -m ipk_jax.train`, `.sweep`, `.eval`, `.plot` and the robot)."""

from __future__ import annotations

import sys
from typing import NoReturn

USER_ERROR = 2  # a bad setting, file or directory: said before anything is written
DIVERGED = 3  # a training run's losses went NaN
ROBOT_FAULT = 4  # the robot's safety rules stopped a real run
INTERRUPTED = 130  # Ctrl-C; SIGTERM and SIGHUP end with 128 + the signal's number (143, 129)


class UserError(ValueError):
    """What was asked cannot be done, found once the command was checked (a gymnasium env that
    cannot be made, a run directory that is busy or not empty, a full disk): on the command line
    one line and status 2, from the Python API this ValueError."""


def fail(err, code: int = USER_ERROR) -> NoReturn:
    """Stop with `error: <err>` on stderr and exit status `code`."""
    print(f"error: {err}", file=sys.stderr, flush=True)
    raise SystemExit(code) from None
