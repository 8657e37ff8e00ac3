"""Deadlines of time-boxed chunks (docs/workflow.md, "Chunked runs").

A deadline is a Unix time (seconds since the epoch, e.g. ``date -d '+5 hours' +%s``) or a duration from
now: a number with the unit ``s``, ``m``, ``h`` or ``d`` (``90m``, ``5h``). The workflow's
``--config deadline=...`` resolves it once and exports the Unix time as ``TRANSNET_DEADLINE`` to every job:

* ``train`` stops before an epoch that would end after it (exit status ``PAUSED``, resume state saved);
* every other command started after it exits at once with ``PAUSED`` and writes nothing.

``TRANSNET_STOP_AFTER_EPOCHS=N`` (``--config stop_after_epochs=N``) makes every ``train`` call stop after N
epochs instead: a deterministic interruption for tests.
"""

from __future__ import annotations

import os
import re
import time

from transnet.errors import TransnetError

DEADLINE_ENV = "TRANSNET_DEADLINE"
STOP_AFTER_ENV = "TRANSNET_STOP_AFTER_EPOCHS"
PAUSED = 75  # EX_TEMPFAIL: the job did not finish and may be retried
_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400}
_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhd])\s*$")


def parse_deadline(text: str | float | int, now: float | None = None, what: str = "deadline") -> float:
    """Unix time of a deadline given as a Unix time or a duration from ``now`` (``90m``, ``5h``)."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text)
    m = _DURATION.match(str(text))
    if m:
        return (time.time() if now is None else now) + float(m[1]) * _UNITS[m[2]]
    try:
        return float(str(text))
    except ValueError:
        raise TransnetError(f"{what} {text!r}: expected a Unix time (e.g. `date -d '+5 hours' +%s`) "
                            "or a duration from now such as 90m, 5h, 3600s") from None


def env_deadline() -> float | None:
    text = os.environ.get(DEADLINE_ENV, "").strip()
    return parse_deadline(text, what=DEADLINE_ENV) if text else None


def env_stop_after_epochs() -> int | None:
    text = os.environ.get(STOP_AFTER_ENV, "").strip()
    if not text:
        return None
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise TransnetError(f"{STOP_AFTER_ENV}={text!r}: expected an integer >= 1")
    return value


if __name__ == "__main__":  # `python -m transnet.deadline 5h`: the Unix time (workflow/chunk.sh)
    import sys

    try:
        print(repr(parse_deadline(sys.argv[1] if len(sys.argv) > 1 else "")))
    except TransnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
