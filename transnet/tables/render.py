"""Render the paper's three tables (and the comparison) as LaTeX from Jinja2 templates.

Input: the tidy results (``transnet.tables.aggregate``). Output: LaTeX fragments (a ``table``
float holding a booktabs ``tabular``; needs ``\\usepackage{booktabs,multirow}``) with the paper's
rows, columns, order and number formats (``transnet.tables.layout``):

* SR / TL / CR with one decimal, epochs and seconds as integers with thousands separators;
* with several seeds a cell reads ``mean $\\pm$ half-width of the 95 % CI``; with one seed the
  bare value, as in the paper;
* a cell without a value reads ``--``; cells the paper leaves blank (Expert epochs and time) stay blank;
* a cell whose job has not finished (tidy ``status`` ``pending``) reads ``pending``.

Templates (``workflow/templates``) use ``<< var >>`` / ``<% block %>`` / ``<# comment #>`` so that
LaTeX braces need no escaping.
"""

from __future__ import annotations

import math
from pathlib import Path

import jinja2
import pandas as pd

from transnet.errors import TransnetError
from transnet.tables.compare import display_rows, is_pending, pending_count, summary_counts
from transnet.tables.layout import (ALL_TABLES, EXTENSION_DOMAINS, LAYOUTS, MAP_SOURCES, is_integer_column,
                                    paper_row_label, row_label, size_row_trajectories, table3_row_source)

DEFAULT_TEMPLATES = Path(__file__).resolve().parents[2] / "workflow" / "templates"
TABLE_TEMPLATES = {"table1": "table1_main.tex.j2", "table2": "table2_set_size.tex.j2",
                   "table3": "table3_realistic.tex.j2", "extension": "extension.tex.j2"}
TABLE_FILES = {t: name.removesuffix(".j2") for t, name in TABLE_TEMPLATES.items()}
COMPARISON_TEMPLATE = "comparison.tex.j2"
MISSING = "--"
PENDING = "pending"

_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))


def format_number(value: float, column: str) -> str:
    return f"{value:,.0f}" if is_integer_column(column) else f"{value:.1f}"


def format_cell(value: float, ci_low: float, ci_high: float, n: int, column: str) -> str:
    """One table cell: ``--`` if missing, ``v`` for one seed, ``v $\\pm$ h`` for several."""
    if value is None or not math.isfinite(value):
        return MISSING
    text = format_number(value, column)
    if n >= 2 and math.isfinite(ci_low) and math.isfinite(ci_high):
        text += r" $\pm$ " + format_number((ci_high - ci_low) / 2, column)
    return text


def _table_rows(tidy: pd.DataFrame, table: str) -> list[str]:
    """Row keys to print: the paper's rows (Table 2: the reproduced sizes if there are any), then extras.
    Table 3: in place of each paper row, the reproduced rows of that map and variant, one per map source
    (LIDAR ingestion first), or the paper row itself (all ``--``) when none was reproduced."""
    paper = [d for d, _ in LAYOUTS[table].rows]
    present = list(dict.fromkeys(tidy.loc[tidy["table"] == table, "domain"]))
    if table == "table2" and present:
        return sorted(present, key=lambda d: (size_row_trajectories(d) or 0, d))
    if table == "extension" and present:  # the configured rows: by domain, then size
        order = list(EXTENSION_DOMAINS)

        def key(d):
            base = d.rsplit("_n", 1)[0]
            return (order.index(base) if base in order else len(order), base, size_row_trajectories(d) or 0)
        return sorted(present, key=key)
    if table == "table3":
        of_paper = {p: sorted((d for d in present if table3_row_source(d)[0] == p),
                              key=lambda d: (MAP_SOURCES.index(table3_row_source(d)[1]), d)) for p in paper}
        rows = [d for p in paper for d in (of_paper[p] or [p])]
        return rows + [d for d in present if d not in rows]
    return paper + [d for d in present if d not in paper]


def table_context(tidy: pd.DataFrame, table: str) -> dict:
    """What a table template needs: ``rows`` -> ``agents`` -> ``cells`` (strings, in column order)."""
    layout = LAYOUTS[table]
    cells = {(r.domain, r.agent, r.column): r for r in tidy[tidy["table"] == table].itertuples(index=False)}
    rows = []
    present = set(tidy.loc[tidy["table"] == table, "domain"])
    for domain in _table_rows(tidy, table):
        agents = []
        for agent, agent_label in layout.agents:
            wanted = set(layout.columns_for(agent))
            texts = []
            for column in layout.columns:
                if column not in wanted:
                    texts.append("")  # blank in the paper too (Expert epochs/time)
                    continue
                r = cells.get((domain, agent, column))
                if r is None:
                    texts.append(MISSING)
                elif is_pending(r):
                    texts.append(PENDING)
                else:
                    texts.append(format_cell(r.value, r.ci_low, r.ci_high, int(r.n), column))
            agents.append({"label": agent_label, "cells": texts})
        label = row_label(table, domain) if domain in present else paper_row_label(table, domain)
        rows.append({"key": domain, "label": latex_escape(label), "agents": agents})
    seeds = int(tidy.loc[tidy["table"] == table, "n"].max()) if (tidy["table"] == table).any() else 0
    return {"rows": rows, "max_seeds": seeds}


def _environment(templates: str | Path) -> jinja2.Environment:
    templates = Path(templates)
    if not templates.is_dir():
        raise TransnetError(f"{templates}: template directory not found")
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates)),
        block_start_string="<%", block_end_string="%>",
        variable_start_string="<<", variable_end_string=">>",
        comment_start_string="<#", comment_end_string="#>",
        trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
        undefined=jinja2.StrictUndefined, autoescape=False,
    )


def _render(env: jinja2.Environment, name: str, **context) -> str:
    try:
        return env.get_template(name).render(**context)
    except jinja2.TemplateNotFound:
        raise TransnetError(f"{Path(env.loader.searchpath[0]) / name}: template not found") from None
    except jinja2.TemplateError as exc:
        raise TransnetError(f"template {name}: {exc}") from None


def render_table(tidy: pd.DataFrame, table: str, templates: str | Path = DEFAULT_TEMPLATES, run: str = "") -> str:
    if table not in ALL_TABLES:
        raise TransnetError(f"unknown table {table!r}; expected one of {list(ALL_TABLES)}")
    return _render(_environment(templates), TABLE_TEMPLATES[table], run=latex_escape(run),
                   **table_context(tidy, table))


def render_comparison_tex(cmp: pd.DataFrame, templates: str | Path = DEFAULT_TEMPLATES, run: str = "") -> str:
    ok, flagged = summary_counts(cmp)
    pending = pending_count(cmp)
    # "±" is not special to LaTeX: escape everything, then make it math
    rows = [{k: latex_escape(v).replace("±", r"$\pm$") for k, v in d.items()} for d in display_rows(cmp)]
    return _render(_environment(templates), COMPARISON_TEMPLATE, run=latex_escape(run), rows=rows,
                   within=ok, flagged=flagged, pending=pending)


def mask_wall_clock(name: str, text: str) -> str:
    """TEXT of the rendered table file NAME without what holds wall-clock seconds, which no two runs share: Table 1's
    Time (s) column (cell 6 of its 11-cell rows) in ``table1_main.tex``, the ``snap_time`` rows elsewhere
    (``results.csv``, the comparison). For comparing two runs' tables byte for byte otherwise."""
    if name == "table1_main.tex":
        lines = []
        for line in text.splitlines():
            cells = line.split("&")
            if len(cells) == 11:
                cells[6] = " T "
            lines.append("&".join(cells))
        return "\n".join(lines)
    return "\n".join(line for line in text.splitlines() if "snap_time" not in line)

