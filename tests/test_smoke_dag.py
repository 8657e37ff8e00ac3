"""End to end: the smoke config runs every stage and renders every table (a few minutes on 2 cores).

Runs ``snakemake -j2 --configfile workflow/configs/smoke.yaml`` with a temporary working directory
(``--directory``; fixture ``smoke_run`` in conftest.py), so nothing is written into the checkout. Set
``TRANSNET_SKIP_SMOKE=1`` to skip it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pandas as pd
import pytest

pytestmark = [
    pytest.mark.slow,
    pytest.mark.shared,
    pytest.mark.skipif(os.environ.get("TRANSNET_SKIP_SMOKE") == "1", reason="TRANSNET_SKIP_SMOKE=1"),
]

TABLE_SHAPES = {  # file: (row groups, agents per group, cells per line)
    "table1_main.tex": (5, 3, 11),
    "table2_set_size.tex": (3, 2, 5),
    "table3_realistic.tex": (10, 2, 5),  # map_source both: Intel and 079 from both sources, the Hospital once
}
NUMBER = re.compile(r"^-?[\d,]+(\.\d)?( \$\\pm\$ [\d,]+(\.\d)?)?$")


@pytest.fixture(scope="module")
def smoke_tables(smoke_run) -> Path:
    return smoke_run / "results" / "smoke" / "tables"


def body_lines(tex: str) -> list[list[str]]:
    body = tex.split("\\midrule", 1)[1].split("\\bottomrule")[0]
    return [[c.strip() for c in line.strip().removesuffix("\\\\").split("&")]
            for line in body.splitlines() if line.strip().endswith("\\\\")]


@pytest.mark.parametrize("name", sorted(TABLE_SHAPES))
def test_smoke_tables_have_the_papers_structure_and_numbers(smoke_tables, name):
    groups, agents, ncols = TABLE_SHAPES[name]
    tex = (smoke_tables / name).read_text()
    assert len(re.findall(r"\\multirow\{%d\}\[2\]\{\*\}" % agents, tex)) == groups
    lines = body_lines(tex)
    assert len(lines) == groups * agents and all(len(cells) == ncols for cells in lines)
    values = [c for cells in lines for c in cells[2:] if c]
    numbers = [c for c in values if NUMBER.match(c)]
    assert all(NUMBER.match(c) or c == "--" for c in values), values
    # SR and CR always exist; TL is "--" where nothing succeeded (likely after 2 epochs)
    assert len(numbers) >= len(values) * 2 // 3, values


def test_smoke_comparison_covers_every_paper_cell(smoke_tables):
    cmp = pd.read_csv(smoke_tables / "comparison.csv")
    assert cmp["paper"].notna().sum() == 105 + 18 + 36 + 24  # Table 3's Intel and 079 cells once per map source
    t3 = cmp[cmp["table"] == "table3"]
    assert sorted(t3.groupby("map_source").size().items()) == [("authors", 36), ("lidar", 24)]
    sr_cr = cmp[cmp["column"].str.endswith(("sr", "cr"))]
    assert sr_cr["reproduced"].notna().all()  # every SR/CR cell was reproduced
    assert set(cmp["within"].dropna().astype(str)) <= {"True", "False"}
    for name in ("comparison.md", "comparison.tex"):
        assert (smoke_tables / name).stat().st_size > 1000
    tidy = pd.read_csv(smoke_tables / "results.csv")
    assert {"table1", "table2", "table3"} == set(tidy["table"])
