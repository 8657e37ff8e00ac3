"""Building config dataclasses from saved dictionaries, with one-line errors."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

from transnet.errors import TransnetError

C = TypeVar("C")


def dataclass_from_dict(cls: type[C], d: dict, source: str, what: str) -> C:
    """``cls(**d)``, refusing unknown keys and bad values with an error naming ``source`` and ``what``."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise TransnetError(f"{source}: unknown {what} keys {unknown}; expected some of {sorted(names)}")
    try:
        return cls(**d)
    except TypeError as exc:
        raise TransnetError(f"{source}: bad {what} ({exc})") from None
