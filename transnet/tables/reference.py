"""The paper's published numbers, typed as tidy data in ``paper_tables/reference/table{1,2,3}.csv``.

Each file has the columns ``table, domain, agent, column, value`` (keys: ``transnet.tables.layout``)
and exactly one row per number the paper prints. ``read_reference`` validates the files against the
layout (unknown keys, duplicates, missing cells, non-numbers are one-line errors).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pandas as pd

from transnet.errors import TransnetError
from transnet.tables.layout import TABLES, expected_cells

REFERENCE_COLUMNS = ["table", "domain", "agent", "column", "value"]
DEFAULT_REFERENCE_DIR = Path(__file__).resolve().parents[2] / "paper_tables" / "reference"


def _read_csv(path: Path, columns: list[str]) -> pd.DataFrame:
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TransnetError(f"{path}: not a readable CSV ({exc})") from None
    if list(df.columns) != columns:
        raise TransnetError(f"{path}: columns {list(df.columns)}; expected {columns}")
    return df


def read_reference_table(path: str | Path, table: str) -> pd.DataFrame:
    """One table's reference numbers, checked cell by cell against the paper's layout."""
    path = Path(path)
    df = _read_csv(path, REFERENCE_COLUMNS)
    if (df["table"] != table).any():
        bad = sorted(set(df["table"]) - {table})
        raise TransnetError(f"{path}: column 'table' must be {table!r} everywhere, found {bad}")
    try:
        df["value"] = df["value"].astype(float)
    except ValueError as exc:
        raise TransnetError(f"{path}: column 'value' must hold numbers ({exc})") from None
    keys = list(zip(df["domain"], df["agent"], df["column"]))
    expected = expected_cells(table)
    dup = sorted(k for k, count in Counter(keys).items() if count > 1)
    unknown = sorted(set(keys) - set(expected))
    missing = [k for k in expected if k not in set(keys)]
    for what, cells in (("duplicate", dup), ("unknown", unknown), ("missing", missing)):
        if cells:
            raise TransnetError(f"{path}: {what} cells (domain, agent, column) {cells[:3]}"
                                f"{' ...' if len(cells) > 3 else ''}; expected the {len(expected)} cells of the paper's {table}")
    order = {k: i for i, k in enumerate(expected)}
    df = df.assign(_o=[order[k] for k in keys]).sort_values("_o").drop(columns="_o")
    return df.reset_index(drop=True)


def read_reference(directory: str | Path = DEFAULT_REFERENCE_DIR) -> pd.DataFrame:
    """All three tables' numbers, in the paper's reading order."""
    directory = Path(directory)
    frames = [read_reference_table(directory / f"{t}.csv", t) for t in TABLES]
    return pd.concat(frames, ignore_index=True)


def reference_value(ref: pd.DataFrame, table: str, domain: str, agent: str, column: str) -> float:
    hit = ref[(ref["table"] == table) & (ref["domain"] == domain) & (ref["agent"] == agent) & (ref["column"] == column)]
    if len(hit) != 1:
        raise KeyError((table, domain, agent, column))
    return float(hit["value"].iloc[0])


__all__ = ["REFERENCE_COLUMNS", "DEFAULT_REFERENCE_DIR", "read_reference", "read_reference_table",
           "reference_value"]
