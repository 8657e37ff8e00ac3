"""The structure of the paper's three tables: rows, agents, columns, labels and number formats.

Everything that renders, compares or checks a table reads it from here, so the paper's layout
is written down once. Keys are the tidy-data keys used in ``paper_tables/reference/*.csv`` and
in the reproduced ``results.csv``:

* ``table``: ``table1`` (main), ``table2`` (Grid S by training-set size), ``table3`` (realistic maps).
* ``domain``: the row group. Table 1: a domain name (``grid10_d`` ...). Table 2:
  ``grid10_s_n{trajectories}`` (``grid10_s_n2000`` ...). Table 3: ``{map}_{d|s}`` (``intel_lab_d`` ...),
  where the map also names the grid's source (``table3_row_source``): ``intel_lab_authors_d`` is the
  authors' cell map, ``intel_lab_d`` our ingestion of the LIDAR rendering; both are the paper's
  ``intel_lab_d`` row.
* ``agent``: ``expert`` | ``qmdpnet`` | ``transnet`` (| ``transnet_learned``, the extension's).
* ``column``: Table 1: ``conv_{epochs,sr,tl,cr}`` and ``snap_{time,epochs,sr,tl,cr}``;
  Tables 2 and 3: ``sr``, ``tl``, ``cr``.

Beyond the paper, ``extension`` (``EXTRA_TABLES``): TransNet with a learned state classifier against the two
networks, Table 1's columns, rows ``{domain}_n{trajectories}`` (``grid10_s_n1000`` ...). It has no reference
values, so ``TABLES`` (the paper's, compared with it) leaves it out; ``ALL_TABLES`` has it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

TABLES = ("table1", "table2", "table3")
EXTRA_TABLES = ("extension",)
ALL_TABLES = TABLES + EXTRA_TABLES
TABLE1_LIKE = ("table1", "extension")  # tables with Table 1's columns (converged and snapshot groups, Expert row)
AGENTS = ("expert", "qmdpnet", "transnet", "transnet_learned")

TABLE1_COLUMNS = ("conv_epochs", "conv_sr", "conv_tl", "conv_cr",
                  "snap_time", "snap_epochs", "snap_sr", "snap_tl", "snap_cr")
EXPERT_COLUMNS = ("conv_sr", "conv_tl", "conv_cr")  # the paper leaves the Expert's other cells blank
METRIC_COLUMNS = ("sr", "tl", "cr")


@dataclass(frozen=True)
class TableLayout:
    name: str
    rows: tuple[tuple[str, str], ...]  # (domain key, label) in the paper's order
    agents: tuple[tuple[str, str], ...]  # (agent key, label as the paper prints it)
    columns: tuple[str, ...]

    def columns_for(self, agent: str) -> tuple[str, ...]:
        if self.name in TABLE1_LIKE and agent == "expert":
            return EXPERT_COLUMNS
        return self.columns


# The paper prints "QMDP-net" in Table 1 and "QMDP-Net" in Tables 2 and 3; we keep its spelling.
LAYOUTS: dict[str, TableLayout] = {
    "table1": TableLayout(
        "table1",
        rows=(("grid10_d", "Grid 10x10 D"), ("grid10_s", "Grid 10x10 S"), ("maze9_s", "Maze 9x9 S"),
              ("dynmaze_v1", "Dynamic Maze V1 9x9 S"), ("dynmaze_v2", "Dynamic Maze V2 9x9 S")),
        agents=(("expert", "Expert"), ("qmdpnet", "QMDP-net"), ("transnet", "TransNet")),
        columns=TABLE1_COLUMNS,
    ),
    "table2": TableLayout(
        "table2",
        rows=(("grid10_s_n2000", "2000"), ("grid10_s_n10000", "10000"), ("grid10_s_n50000", "50000")),
        agents=(("qmdpnet", "QMDP-Net"), ("transnet", "TransNet")),
        columns=METRIC_COLUMNS,
    ),
    "table3": TableLayout(
        "table3",
        rows=(("intel_lab_d", "Intel Lab 101x99 D"), ("intel_lab_s", "Intel Lab 101x99 S"),
              ("fr079_d", "Building 079 145x57 D"), ("fr079_s", "Building 079 145x57 S"),
              ("hospital_d", "Hospital 193x104 D"), ("hospital_s", "Hospital 193x104 S")),
        agents=(("qmdpnet", "QMDP-Net"), ("transnet", "TransNet")),
        columns=METRIC_COLUMNS,
    ),
    "extension": TableLayout(
        "extension",
        rows=(("grid10_s_n1000", "Grid 10x10 S, 1,000 traj."), ("grid10_s_n5000", "Grid 10x10 S, 5,000 traj."),
              ("maze9_s_n1000", "Maze 9x9 S, 1,000 traj."), ("maze9_s_n5000", "Maze 9x9 S, 5,000 traj.")),
        agents=(("expert", "Expert"), ("qmdpnet", "QMDP-Net"), ("transnet", "TransNet"),
                ("transnet_learned", "TransNet-L")),
        columns=TABLE1_COLUMNS,
    ),
}

# Table 3 row labels for maps the paper does not have fall back to "<map> D|S".
_MAP_ROW = re.compile(r"^(?P<map>[a-z0-9_-]+)_(?P<variant>[ds])$")
_SIZE_ROW = re.compile(r"^(?P<domain>[a-z0-9_]+)_n(?P<ntraj>\d+)$")


EXTENSION_DOMAINS = {"grid10_d": "Grid 10x10 D", "grid10_s": "Grid 10x10 S", "maze9_s": "Maze 9x9 S"}


def size_row_trajectories(domain_key: str) -> int | None:
    """Number of training trajectories of a Table 2 row key (``grid10_s_n2000`` -> 2000)."""
    m = _SIZE_ROW.match(domain_key)
    return int(m["ntraj"]) if m else None


# Table 3's map sources (config table3.map_source, docs/maps.md). A map "<building>_authors" is the authors'
# cell map of <building>, the grid the paper used; any other map is our ingestion of a LIDAR rendering,
# except the buildings whose only source is the authors' map (the Hospital: hospital.json ingests it as is).
MAP_SOURCES = ("lidar", "authors")
MAP_SOURCE_LABELS = {"lidar": "LIDAR ingestion", "authors": "authors' map"}
AUTHORS_SUFFIX = "_authors"
AUTHORS_ONLY = ("hospital",)


def table3_row_source(domain_key: str) -> tuple[str, str]:
    """A Table 3 row key -> (the paper's row key, map source): ``intel_lab_authors_d`` -> ``("intel_lab_d",
    "authors")``, ``intel_lab_d`` -> ``("intel_lab_d", "lidar")``, ``hospital_s`` -> ``("hospital_s", "authors")``.
    A key that is no ``{map}_{d|s}`` comes back unchanged with source ``""``."""
    m = _MAP_ROW.match(domain_key)
    if not m:
        return domain_key, ""
    name, variant = m["map"], m["variant"]
    if name.endswith(AUTHORS_SUFFIX) and len(name) > len(AUTHORS_SUFFIX):
        return f"{name.removesuffix(AUTHORS_SUFFIX)}_{variant}", "authors"
    return domain_key, "authors" if name in AUTHORS_ONLY else "lidar"


def paper_row_label(table: str, domain_key: str) -> str:
    """The label the paper prints for one of its rows (no map source)."""
    return dict(LAYOUTS[table].rows).get(domain_key, domain_key)


def row_label(table: str, domain_key: str) -> str:
    """Label of a reproduced row; Table 3's name the map source (``Intel Lab 101x99 D (authors' map)``)."""
    if table == "table3":
        paper_key, source = table3_row_source(domain_key)
        known = dict(LAYOUTS[table].rows)
        if paper_key in known:
            base = known[paper_key]
        else:
            m = _MAP_ROW.match(paper_key)
            base = f"{m['map']} {m['variant'].upper()}" if m else domain_key
        return f"{base} ({MAP_SOURCE_LABELS[source]})" if source else base
    known = dict(LAYOUTS[table].rows)
    if domain_key in known:
        return known[domain_key]
    if table == "extension":
        m = _SIZE_ROW.match(domain_key)
        if m:
            return f"{EXTENSION_DOMAINS.get(m['domain'], m['domain'])}, {int(m['ntraj']):,} traj."
    if table == "table2":
        n = size_row_trajectories(domain_key)
        return str(n) if n is not None else domain_key
    return domain_key


def metric_of(column: str) -> str:
    """``conv_sr`` -> ``sr``; ``snap_time`` -> ``time``; ``tl`` -> ``tl``."""
    return column.split("_", 1)[1] if column.startswith(("conv_", "snap_")) else column


def is_integer_column(column: str) -> bool:
    """Epoch counts and training seconds are printed as integers with thousands separators."""
    return metric_of(column) in ("epochs", "time")


def expected_cells(table: str) -> list[tuple[str, str, str]]:
    """Every (domain, agent, column) the paper prints a number for, in reading order."""
    layout = LAYOUTS[table]
    return [(d, a, c) for d, _ in layout.rows for a, _ in layout.agents for c in layout.columns_for(a)]
