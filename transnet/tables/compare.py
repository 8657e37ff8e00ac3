"""The reviewer's diff: every paper number next to the reproduced one, with a tolerance flag.

``compare(tidy, reference)`` returns one row per cell of the paper (plus reproduced cells the paper
does not have), columns ``COMPARISON_COLUMNS``:

* ``paper``, ``reproduced`` (with ``ci_low``, ``ci_high``, ``n`` from the tidy results), ``diff`` =
  reproduced - paper;
* ``tolerance``: the rule applied, ``within``: True / False, empty where a side is missing or the
  column has no tolerance;
* ``status``: the tidy cell's ``done`` / ``pending`` (its job has not finished: the text forms read
  ``pending``), empty where nothing was reproduced.

Tolerances (``Tolerance``; defaults from the issue): SR and CR within +-5 percentage points, TL within
+-15 % of the paper's value, the snapshot's epoch exactly (it is a configuration fact). Training
epochs and seconds get no flag: the paper's times are from another CPU, and its epoch counts are
one training run each.

Row matching: by key, except Table 2 when the reproduced sizes are not the paper's (reduced
configs): then the reproduced rows are matched to the paper's by rank of training-set size, and
``paper_domain`` names the paper row each was compared with. Table 3: every reproduced row is compared
with the paper's row of its map and variant, whatever the map source (``table3_row_source``), so with
``table3.map_source: both`` a paper cell has two rows; ``map_source`` names each row's source
(``lidar`` | ``authors``; empty outside Table 3 and where nothing was reproduced).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from transnet.tables.layout import (LAYOUTS, metric_of, paper_row_label, row_label, size_row_trajectories,
                                    table3_row_source)

COMPARISON_COLUMNS = ["table", "domain", "paper_domain", "map_source", "agent", "column", "paper", "reproduced",
                      "ci_low", "ci_high", "n", "diff", "tolerance", "within", "status"]


@dataclass(frozen=True)
class Tolerance:
    sr: float = 5.0  # percentage points
    tl_rel: float = 0.15  # fraction of the paper's TL
    cr: float = 5.0  # percentage points

    def rule(self, column: str, paper: float) -> tuple[float | None, str]:
        """(allowed |diff| or None for no flag, human-readable rule)."""
        metric = metric_of(column)
        if metric == "sr":
            return self.sr, f"±{self.sr:g} pts"
        if metric == "cr":
            return self.cr, f"±{self.cr:g} pts"
        if metric == "tl":
            return (self.tl_rel * abs(paper) if math.isfinite(paper) else None), f"±{100 * self.tl_rel:g}%"
        if column == "snap_epochs":
            return 0.0, "exact"
        return None, ""


def _table2_row_map(tidy_domains: list[str], paper_domains: list[str]) -> dict[str, str]:
    """Reproduced Table 2 row -> paper row: by key when all keys are the paper's, else by size rank."""
    if set(tidy_domains) <= set(paper_domains):
        return {d: d for d in tidy_domains}
    by_size = sorted(tidy_domains, key=lambda d: (size_row_trajectories(d) or 0, d))
    paper_by_size = sorted(paper_domains, key=lambda d: size_row_trajectories(d) or 0)
    return dict(zip(by_size, paper_by_size))


def compare(tidy: pd.DataFrame, reference: pd.DataFrame, tolerance: Tolerance = Tolerance()) -> pd.DataFrame:
    repro = {(r.table, r.domain, r.agent, r.column): r for r in tidy.itertuples(index=False)}
    paper_domain_of: dict[tuple[str, str], str] = {}
    t2_repro = sorted({d for (t, d, _, _) in repro if t == "table2"})
    t2_paper = [d for d, _ in LAYOUTS["table2"].rows]
    for d, p in _table2_row_map(t2_repro, t2_paper).items():
        paper_domain_of[("table2", d)] = p
    for d in sorted({d for (t, d, _, _) in repro if t == "table3"}):
        paper_domain_of[("table3", d)] = table3_row_source(d)[0]
    repro_of_paper: dict[tuple[str, str], list[str]] = {}
    for (t, d), p in paper_domain_of.items():
        repro_of_paper.setdefault((t, p), []).append(d)
    for ds in repro_of_paper.values():  # Table 3: LIDAR ingestion first, then the authors' map
        ds.sort(key=lambda d: (table3_row_source(d)[1] != "lidar", d))

    rows = []
    used = set()
    for r in reference.itertuples(index=False):
        reproduced = repro_of_paper.get((r.table, r.domain))
        for domain in reproduced or [r.domain]:
            key = (r.table, domain, r.agent, r.column)
            used.add(key)
            source = _source(r.table, domain) if reproduced else ""
            rows.append(_row(r.table, domain, r.domain, source, r.agent, r.column, float(r.value), repro.get(key),
                             tolerance))
    for key, rep in repro.items():  # reproduced cells without a paper counterpart
        if key not in used:
            table, domain, agent, column = key
            paper_domain = paper_domain_of.get((table, domain), "")
            rows.append(_row(table, domain, paper_domain, _source(table, domain), agent, column, math.nan, rep,
                             tolerance))
    df = pd.DataFrame(rows, columns=COMPARISON_COLUMNS)
    df["within"] = df["within"].astype("boolean")
    return df


def _source(table: str, domain: str) -> str:
    return table3_row_source(domain)[1] if table == "table3" else ""


def is_pending(row) -> bool:
    """A tidy or comparison row whose job has not finished."""
    return getattr(row, "status", "") == "pending"


def _row(table, domain, paper_domain, source, agent, column, paper, rep, tolerance: Tolerance) -> tuple:
    status = "" if rep is None else ("pending" if is_pending(rep) else "done")
    if status == "pending":
        rep = None
    value = float(rep.value) if rep is not None else math.nan
    lo = float(rep.ci_low) if rep is not None else math.nan
    hi = float(rep.ci_high) if rep is not None else math.nan
    n = int(rep.n) if rep is not None else 0
    diff = value - paper if math.isfinite(value) and math.isfinite(paper) else math.nan
    limit, rule = tolerance.rule(column, paper)
    within = None if (limit is None or not math.isfinite(diff)) else bool(abs(diff) <= limit + 1e-9)
    return (table, domain, paper_domain, source, agent, column, paper, value, lo, hi, n, diff, rule, within, status)


def summary_counts(cmp: pd.DataFrame) -> tuple[int, int]:
    """(cells within tolerance, cells with a flag)."""
    flagged = cmp["within"].dropna()
    return int(flagged.sum()), int(len(flagged))


def pending_count(cmp: pd.DataFrame) -> int:
    return int((cmp["status"] == "pending").sum()) if "status" in cmp else 0


# ---------------------------------------------------------------------------------------------------
# Text forms (the LaTeX form is rendered from a template by transnet.tables.render)

def fmt_value(v: float, column: str) -> str:
    if not math.isfinite(v):
        return "--"
    return f"{v:,.0f}" if metric_of(column) in ("epochs", "time") else f"{v:.1f}"


def fmt_reproduced(row, pm: str = "±") -> str:
    """Reproduced value with its interval: ``v ± h`` (symmetric, several seeds) or ``v [lo, hi]``;
    ``pending`` while its job has not finished."""
    if is_pending(row):
        return "pending"
    text = fmt_value(row.reproduced, row.column)
    lo, hi = row.ci_low, row.ci_high
    if text == "--" or not (math.isfinite(lo) and math.isfinite(hi)):
        return text
    if row.n >= 2:
        return f"{text} {pm} {fmt_value((hi - lo) / 2, row.column)}"
    return f"{text} [{fmt_value(lo, row.column)}, {fmt_value(hi, row.column)}]"


def fmt_diff(v: float, column: str) -> str:
    return "--" if not math.isfinite(v) else ("+" if v > 0 else "") + fmt_value(v, column)


def fmt_within(v) -> str:
    return "" if pd.isna(v) else ("yes" if v else "no")


def display_rows(cmp: pd.DataFrame, pm: str = "±") -> list[dict[str, str]]:
    """The comparison as display strings (shared by the Markdown and LaTeX forms)."""
    out = []
    for r in cmp.itertuples(index=False):
        if r.table == "table3":  # the label names the map and variant (= the paper row) and the source
            domain = row_label(r.table, r.domain) if r.map_source else paper_row_label(r.table, r.domain)
        else:
            domain = row_label(r.table, r.domain)
            if r.paper_domain and r.paper_domain != r.domain:
                domain += f" (paper: {row_label(r.table, r.paper_domain)})"
        out.append({
            "table": r.table.replace("table", "Table "),
            "domain": domain,
            "agent": dict(LAYOUTS["table1"].agents)[r.agent].replace("QMDP-net", "QMDP-Net"),
            "column": r.column,
            "paper": fmt_value(r.paper, r.column),
            "reproduced": fmt_reproduced(r, pm),
            "diff": fmt_diff(r.diff, r.column),
            "tolerance": r.tolerance,
            "within": fmt_within(r.within),
        })
    return out


def to_markdown(cmp: pd.DataFrame, title: str = "Paper vs reproduction") -> str:
    ok, flagged = summary_counts(cmp)
    pending = pending_count(cmp)
    header = ["Table", "Domain", "Agent", "Column", "Paper", "Reproduced", "Diff", "Tolerance", "Within"]
    lines = [f"# {title}", "",
             f"{ok} of {flagged} flagged cells within tolerance. Reproduced: value ± 95 % CI half-width over "
             "seeds (n ≥ 2 seeds) or value [95 % CI over episodes] (one seed); `--` = not available"
             + (f"; `pending` = its job has not finished ({pending} cells)." if pending else "."), "",
             "| " + " | ".join(header) + " |", "|" + "|".join(["---"] * 4 + ["---:"] * 3 + ["---"] * 2) + "|"]
    for d in display_rows(cmp):
        lines.append("| " + " | ".join(d[k.lower()] for k in header) + " |")
    return "\n".join(lines) + "\n"
