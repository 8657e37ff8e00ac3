"""Collect evaluation summaries into one tidy CSV of every reproduced number.

Input: *entries*, each saying which table cell group one evaluation summary feeds::

    Entry(table="table1", domain="grid10_d", agent="qmdpnet", group="converged", seed=0,
          summary="results/.../summary.csv", log="results/.../log.csv")

``summary`` is a summary CSV of ``python -m transnet evaluate`` (one row; columns in
docs/ARCHITECTURE.md). ``log`` is the training log (``DIR/log.csv``), needed only for Table 1's
converged "Epochs" when it counts the epochs run (SPEC Q6 default, ``epochs="total"``).

Which columns an entry fills (column keys: ``transnet.tables.layout``):

=========  ==========  =======================================================================
table      group       columns
=========  ==========  =======================================================================
table1     converged   conv_sr, conv_tl, conv_cr; networks also conv_epochs (total epochs run,
                       or the best epoch with ``epochs="best"``)
table1     snapshot    snap_time (summary ``train_seconds``), snap_epochs (summary ``epoch``),
                       snap_sr, snap_tl, snap_cr
table2/3   converged   sr, tl, cr
=========  ==========  =======================================================================

Output (one row per cell): ``table, domain, agent, column, value, ci_low, ci_high, n, status``.
``n`` is the number of seeds (independent training runs) behind the value. With one seed the
SR/TL/CR interval is the evaluation's own 95 % CI over episodes (from the summary); with two or
more seeds ``value`` is the mean over seeds and the interval is Student's t 95 % CI of that mean.
A cell no seed could fill (e.g. TL when nothing succeeded) has an empty value and ``n = 0``.
``status`` is ``done``, or ``pending`` (value empty, ``n = 0``) when ``allow_pending`` is set and a file
of one of the cell's entries does not exist yet (its evaluation or training has not finished): a cell is
never filled from some of its seeds only.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from transnet.errors import TransnetError
from transnet.io import atomic_write_text
from transnet.tables.layout import AGENTS, ALL_TABLES, LAYOUTS, TABLE1_LIKE, size_row_trajectories

TIDY_COLUMNS = ["table", "domain", "agent", "column", "value", "ci_low", "ci_high", "n", "status"]
STATUSES = ("done", "pending")
SUMMARY_COLUMNS = ["label", "agent", "domain", "checkpoint", "epoch", "train_seconds", "n",
                   "sr", "sr_ci_low", "sr_ci_high", "tl", "tl_ci_low", "tl_ci_high",
                   "cr", "cr_ci_low", "cr_ci_high"]
GROUPS = ("converged", "snapshot")
EPOCHS_MODES = ("total", "best")
_ENTRY_KEYS = ("table", "domain", "agent", "group", "seed", "summary", "log")


@dataclass(frozen=True)
class Entry:
    table: str
    domain: str
    agent: str
    group: str
    seed: int
    summary: str
    log: str | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.table not in ALL_TABLES:
            problems.append(f"table must be one of {list(ALL_TABLES)}, got {self.table!r}")
        if self.agent not in AGENTS:
            problems.append(f"agent must be one of {list(AGENTS)}, got {self.agent!r}")
        if self.group not in GROUPS:
            problems.append(f"group must be one of {list(GROUPS)}, got {self.group!r}")
        if self.group == "snapshot" and (self.table not in TABLE1_LIKE or self.agent == "expert"):
            problems.append("group 'snapshot' exists only for Table 1 networks")
        if self.table not in TABLE1_LIKE and self.agent == "expert":
            problems.append(f"{self.table} has no Expert row")
        if not self.domain:
            problems.append("domain is empty")
        if problems:
            raise TransnetError(f"aggregate entry {self.describe()}: {'; '.join(problems)}")

    def describe(self) -> str:
        return f"{self.table}/{self.domain}/{self.agent}/{self.group}/s{self.seed}"


def parse_entry(text: str) -> Entry:
    """``table=table1,domain=grid10_d,agent=qmdpnet,group=converged,seed=0,summary=PATH[,log=PATH]``."""
    fields: dict[str, str] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        if not sep or key not in _ENTRY_KEYS or key in fields:
            raise TransnetError(f"--entry {text!r}: expected comma-separated key=value pairs with keys "
                                f"{list(_ENTRY_KEYS)} (each once), bad part {part!r}")
        fields[key] = value
    missing = [k for k in _ENTRY_KEYS[:-1] if k not in fields]
    if missing:
        raise TransnetError(f"--entry {text!r}: missing keys {missing}")
    try:
        seed = int(fields.pop("seed"))
    except ValueError:
        raise TransnetError(f"--entry {text!r}: seed must be an integer") from None
    return Entry(seed=seed, **fields)


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TransnetError(f"{path}: not a readable CSV ({exc})") from None


def read_summary(path: str | Path) -> dict[str, float | str]:
    """The single row of an evaluation summary CSV; numbers as floats (NaN where empty)."""
    path = Path(path)
    df = _read_csv(path)
    missing = [c for c in SUMMARY_COLUMNS if c not in df.columns]
    if missing:
        raise TransnetError(f"{path}: missing columns {missing}; expected the summary columns {SUMMARY_COLUMNS}")
    if len(df) != 1:
        raise TransnetError(f"{path}: expected exactly one summary row, found {len(df)}")
    row = df.iloc[0]
    out: dict[str, float | str] = {}
    for c in SUMMARY_COLUMNS:
        if c in ("label", "agent", "domain", "checkpoint"):
            out[c] = "" if pd.isna(row[c]) else str(row[c])
        else:
            try:
                out[c] = float(row[c]) if not pd.isna(row[c]) else math.nan
            except (TypeError, ValueError):
                raise TransnetError(f"{path}: column {c!r} must be a number, got {row[c]!r}") from None
    return out


def total_epochs(log_path: str | Path) -> float:
    """Epochs a training run completed: the largest ``epoch`` in its ``log.csv`` (epochs count from 1)."""
    path = Path(log_path)
    df = _read_csv(path)
    if "epoch" not in df.columns or df["epoch"].dropna().empty:
        raise TransnetError(f"{path}: expected a training log with a non-empty 'epoch' column")
    return float(pd.to_numeric(df["epoch"], errors="coerce").max())


def _prefix(entry: Entry) -> str:
    if entry.table not in TABLE1_LIKE:
        return ""
    return {"converged": "conv_", "snapshot": "snap_"}[entry.group]


def entry_columns(entry: Entry) -> list[str]:
    """The columns an entry fills, in the order ``entry_values`` returns them (no file is read)."""
    columns = [f"{_prefix(entry)}{m}" for m in ("sr", "tl", "cr")]
    if entry.table in TABLE1_LIKE and entry.agent != "expert":
        columns = (["snap_time", "snap_epochs"] if entry.group == "snapshot" else ["conv_epochs"]) + columns
    return columns


def entry_files(entry: Entry, epochs: str = "total") -> list[str]:
    """The files an entry reads: its summary, and the training log for Table 1's epochs run."""
    needs_log = entry.table in TABLE1_LIKE and entry.agent != "expert" and entry.group == "converged" and epochs == "total"
    return [entry.summary] + ([entry.log] if needs_log and entry.log else [])


def entry_values(entry: Entry, epochs: str = "total") -> list[tuple[str, float, float, float]]:
    """(column, value, ci_low, ci_high) for one entry; intervals NaN where the summary has none."""
    s = read_summary(entry.summary)
    prefix = _prefix(entry)
    values = [(f"{prefix}{m}", s[m], s[f"{m}_ci_low"], s[f"{m}_ci_high"]) for m in ("sr", "tl", "cr")]
    if entry.table in TABLE1_LIKE and entry.agent != "expert":
        if entry.group == "snapshot":
            values = [("snap_time", s["train_seconds"], math.nan, math.nan),
                      ("snap_epochs", s["epoch"], math.nan, math.nan)] + values
        elif epochs == "best":
            values = [("conv_epochs", s["epoch"], math.nan, math.nan)] + values
        else:
            if not entry.log:
                raise TransnetError(f"aggregate entry {entry.describe()}: Table 1's converged Epochs "
                                    f"(epochs='total') needs the training log (log=PATH)")
            values = [("conv_epochs", total_epochs(entry.log), math.nan, math.nan)] + values
    return [(c, float(v), float(lo), float(hi)) for c, v, lo, hi in values]


def _combine(per_seed: list[tuple[int, float, float, float]]) -> tuple[float, float, float, int]:
    """Mean over seeds with a t interval, or the single seed's own interval."""
    finite = [(v, lo, hi) for _, v, lo, hi in per_seed if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan, math.nan, 0
    if len(finite) == 1:
        v, lo, hi = finite[0]
        return v, lo, hi, 1
    x = np.array([v for v, _, _ in finite])
    n = len(x)
    mean = float(x.mean())
    half = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half, n


def _sort_key(table: str, domain: str, agent: str, column: str) -> tuple:
    layout = LAYOUTS[table]
    rows = [d for d, _ in layout.rows]
    if domain in rows:
        row = (0, rows.index(domain), "")
    else:  # rows the paper does not have: Table 2 by size, others by name
        n = size_row_trajectories(domain)
        row = (1, n if n is not None else 0, domain)
    cols = list(layout.columns)
    return (ALL_TABLES.index(table), row, AGENTS.index(agent), cols.index(column) if column in cols else len(cols))


def aggregate(entries: list[Entry], epochs: str = "total", allow_pending: bool = False) -> pd.DataFrame:
    """The tidy table of every reproduced number (columns ``TIDY_COLUMNS``).

    With ``allow_pending`` an entry whose files do not all exist makes its cells ``pending`` (instead of
    a "file not found" error), whatever the cell's other entries hold.
    """
    if epochs not in EPOCHS_MODES:
        raise TransnetError(f"epochs must be one of {list(EPOCHS_MODES)}, got {epochs!r}")
    if not entries:
        raise TransnetError("aggregate: no entries given")
    cells: dict[tuple[str, str, str, str], list[tuple[int, float, float, float]]] = defaultdict(list)
    pending: set[tuple[str, str, str, str]] = set()
    for entry in entries:
        if allow_pending and not all(Path(f).is_file() for f in entry_files(entry, epochs)):
            for column in entry_columns(entry):
                key = (entry.table, entry.domain, entry.agent, column)
                pending.add(key)
                cells[key]  # noqa: B018 - the cell exists, without values
            continue
        for column, v, lo, hi in entry_values(entry, epochs):
            key = (entry.table, entry.domain, entry.agent, column)
            if any(seed == entry.seed for seed, *_ in cells[key]):
                raise TransnetError(f"aggregate: two entries fill {key} for seed {entry.seed} "
                                    f"(second: {entry.summary})")
            cells[key].append((entry.seed, v, lo, hi))
    rows = []
    for key in sorted(cells, key=lambda k: _sort_key(*k)):
        if key in pending:
            rows.append((*key, math.nan, math.nan, math.nan, 0, "pending"))
        else:
            rows.append((*key, *_combine(cells[key]), "done"))
    return pd.DataFrame(rows, columns=TIDY_COLUMNS)


def read_tidy(path: str | Path) -> pd.DataFrame:
    """Read a tidy results CSV written by ``write_tidy`` (validated)."""
    path = Path(path)
    if not path.is_file():
        raise TransnetError(f"{path}: file not found")
    try:
        df = pd.read_csv(path, dtype={"table": str, "domain": str, "agent": str, "column": str, "status": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TransnetError(f"{path}: not a readable CSV ({exc})") from None
    if list(df.columns) != TIDY_COLUMNS:
        raise TransnetError(f"{path}: columns {list(df.columns)}; expected {TIDY_COLUMNS}")
    bad_tables = sorted(set(df["table"]) - set(ALL_TABLES))
    bad_agents = sorted(set(df["agent"]) - set(AGENTS))
    if bad_tables or bad_agents:
        raise TransnetError(f"{path}: unknown tables {bad_tables} / agents {bad_agents}; "
                            f"expected {list(ALL_TABLES)} / {list(AGENTS)}")
    for c in ("value", "ci_low", "ci_high", "n"):
        if not pd.api.types.is_numeric_dtype(df[c]):
            raise TransnetError(f"{path}: column {c!r} must hold numbers")
    bad_status = sorted(set(df["status"].fillna("")) - set(STATUSES))
    if bad_status:
        raise TransnetError(f"{path}: column 'status' holds {bad_status}; expected one of {list(STATUSES)}")
    return df


def write_tidy(df: pd.DataFrame, path: str | Path) -> None:
    atomic_write_text(path, df.to_csv(index=False, float_format="%.10g", lineterminator="\n"))
