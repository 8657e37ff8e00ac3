"""The paper's numbers as data, aggregation of summaries, LaTeX rendering and the reviewer's comparison."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from transnet import cli
from transnet.errors import TransnetError
from transnet.tables.aggregate import (TIDY_COLUMNS, Entry, aggregate, parse_entry, read_tidy, total_epochs,
                                       write_tidy)
from transnet.tables.compare import Tolerance, compare, summary_counts, to_markdown
from transnet.tables.layout import LAYOUTS, TABLES, expected_cells, row_label, table3_row_source
from transnet.tables.reference import DEFAULT_REFERENCE_DIR, read_reference, read_reference_table, reference_value
from transnet.tables.render import format_cell, render_comparison_tex, render_table

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SUMMARY_HEADER = ("label,agent,domain,checkpoint,epoch,train_seconds,n,sr,sr_ci_low,sr_ci_high,"
                  "tl,tl_ci_low,tl_ci_high,cr,cr_ci_low,cr_ci_high")


@pytest.fixture(scope="module")
def ref():
    return read_reference()


# ---------------------------------------------------------------------------------------------------
# Reference numbers

@pytest.mark.parametrize("cell, value", [
    (("table1", "grid10_d", "expert", "conv_sr"), 95.0),
    (("table1", "grid10_s", "qmdpnet", "conv_epochs"), 754),
    (("table1", "grid10_s", "transnet", "snap_time"), 3092),
    (("table1", "dynmaze_v2", "qmdpnet", "snap_epochs"), 250),
    (("table1", "dynmaze_v1", "transnet", "conv_tl"), 18.6),
    (("table1", "maze9_s", "expert", "conv_cr"), 10.5),
    (("table2", "grid10_s_n2000", "qmdpnet", "sr"), 70.4),
    (("table2", "grid10_s_n50000", "transnet", "cr"), 6.8),
    (("table3", "hospital_s", "transnet", "tl"), 193.3),
    (("table3", "intel_lab_s", "qmdpnet", "sr"), 4.0),
])
def test_reference_spot_cells(ref, cell, value):
    assert reference_value(ref, *cell) == value


def test_reference_has_every_cell_once(ref):
    assert len(ref) == 105 + 18 + 36
    for t in TABLES:
        sub = ref[ref["table"] == t]
        assert list(zip(sub["domain"], sub["agent"], sub["column"])) == expected_cells(t)


def _spec_section7() -> str:
    spec = SHARED / "SPEC.md"
    if not spec.is_file():
        pytest.skip(f"{spec} not found (the shared reference material is absent)")
    text = spec.read_text()
    return text[text.index("## 7."):text.index("## 8.")]


def _num(s: str) -> float:
    return float(s.replace(",", ""))


def test_reference_matches_spec_section7_table1(ref):
    rows = [line for line in _spec_section7().split("**Table 2")[0].splitlines() if line.startswith("| ")]
    body = [[c.strip() for c in line.strip("|").split("|")] for line in rows[1:]]  # drop the header
    domains = [d for d, _ in LAYOUTS["table1"].rows]
    assert len(body) == 15
    for i, cells in enumerate(body):
        domain, agent = domains[i // 3], ("expert", "qmdpnet", "transnet")[i % 3]
        if agent == "expert":
            assert [_num(c) for c in cells[3:6]] == [reference_value(ref, "table1", domain, agent, c)
                                                     for c in ("conv_sr", "conv_tl", "conv_cr")]
        else:
            got = [reference_value(ref, "table1", domain, agent, c) for c in LAYOUTS["table1"].columns]
            assert [_num(c) for c in cells[2:]] == got, (domain, agent)


@pytest.mark.parametrize("table", ["table2", "table3"])
def test_reference_matches_spec_section7_tables_2_3(ref, table):
    section = _spec_section7()
    part = section.split("**Table 2")[1].split("**Table 3")[0] if table == "table2" else section.split("**Table 3")[1]
    rows = [line for line in part.splitlines() if re.match(r"^\| .* \| [\d.]+ / ", line)]
    keys = [d for d, _ in LAYOUTS[table].rows]
    assert len(rows) == len(keys)
    for key, line in zip(keys, rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        for agent, triple in zip(("qmdpnet", "transnet"), cells[1:3]):
            assert [_num(x) for x in triple.split("/")] == [reference_value(ref, table, key, agent, c)
                                                           for c in ("sr", "tl", "cr")], (key, agent)


def test_reference_matches_paper_tex(ref):
    """Every number in the paper's three tabulars, in reading order, equals the reference CSVs."""
    tex = SHARED / "paper" / "transnet_paper.tex"
    if not tex.is_file():
        pytest.skip(f"{tex} not found (the shared reference material is absent)")
    text = tex.read_text()
    bodies = re.findall(r"\\begin\{tabular\}\{[^}]*\}(.*?)\\end\{tabular\}", text, flags=re.S)
    by_order = {"table2": bodies[0], "table3": bodies[1], "table1": bodies[2]}  # order in the source
    for table, body in by_order.items():
        numbers = []
        for line in body.splitlines():
            if "&" not in line or "textbf" in line:
                continue
            cells = [c.strip() for c in line.replace("\\\\", "").split("&")][2:]
            numbers += [_num(c) for c in cells if c]
        sub = ref[ref["table"] == table]
        assert numbers == list(sub["value"]), table


def test_reference_validation_errors(tmp_path):
    src = DEFAULT_REFERENCE_DIR / "table2.csv"
    lines = src.read_text().splitlines()
    (tmp_path / "missing.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(TransnetError, match="missing cells"):
        read_reference_table(tmp_path / "missing.csv", "table2")
    (tmp_path / "dup.csv").write_text("\n".join(lines + [lines[-1]]) + "\n")
    with pytest.raises(TransnetError, match="duplicate cells"):
        read_reference_table(tmp_path / "dup.csv", "table2")
    (tmp_path / "nan.csv").write_text("\n".join(lines[:-1] + [lines[-1].rsplit(",", 1)[0] + ",abc"]) + "\n")
    with pytest.raises(TransnetError, match="numbers"):
        read_reference_table(tmp_path / "nan.csv", "table2")
    with pytest.raises(TransnetError, match="must be 'table3'"):
        read_reference_table(src, "table3")


# ---------------------------------------------------------------------------------------------------
# Aggregation

def _three(v, ci):
    return ",," if v is None else f"{v},{v - ci},{v + ci}"


def summary(path: Path, sr, tl, cr, epoch="", seconds="", ci=1.0) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    row = f"x,network,grid10_d,best,{epoch},{seconds},500,{_three(sr, ci)},{_three(tl, ci)},{_three(cr, ci)}"
    path.write_text(SUMMARY_HEADER + "\n" + row + "\n")
    return str(path)


def train_log(path: Path, epochs: int) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("epoch,train_loss,valid_loss\n" + "".join(f"{e},1.0,1.0\n" for e in range(1, epochs + 1)))
    return str(path)


def test_aggregate_one_seed_keeps_episode_ci_and_counts_epochs(tmp_path):
    entries = [
        Entry("table1", "grid10_d", "expert", "converged", 0, summary(tmp_path / "e.csv", 95.0, 7.4, 0.0)),
        Entry("table1", "grid10_d", "qmdpnet", "converged", 0,
              summary(tmp_path / "b.csv", 99.0, 7.6, 0.4, epoch=200), train_log(tmp_path / "log.csv", 230)),
        Entry("table1", "grid10_d", "qmdpnet", "snapshot", 0,
              summary(tmp_path / "s.csv", 80.0, 13.0, 7.0, epoch=100, seconds=1234.5)),
    ]
    tidy = aggregate(entries)
    assert list(tidy.columns) == TIDY_COLUMNS
    cell = {(r.agent, r.column): r for r in tidy.itertuples()}
    assert cell[("qmdpnet", "conv_epochs")].value == 230  # epochs run (SPEC Q6), not the best epoch
    assert aggregate(entries, epochs="best").set_index(["agent", "column"]).loc[("qmdpnet", "conv_epochs"), "value"] == 200
    assert cell[("qmdpnet", "snap_time")].value == 1234.5 and cell[("qmdpnet", "snap_epochs")].value == 100
    sr = cell[("qmdpnet", "conv_sr")]
    assert (sr.value, sr.ci_low, sr.ci_high, sr.n) == (99.0, 98.0, 100.0, 1)
    assert ("expert", "conv_epochs") not in cell and ("expert", "snap_sr") not in cell
    # the paper's column order, Expert first
    assert [c for a, c in cell if a == "qmdpnet"] == list(LAYOUTS["table1"].columns)


def test_aggregate_several_seeds_mean_and_t_interval(tmp_path):
    srs = [90.0, 94.0, 98.0]
    entries = [Entry("table2", "grid10_s_n2000", "transnet", "converged", s,
                     summary(tmp_path / f"s{s}.csv", sr, 15.0 if s else None, 10.0)) for s, sr in enumerate(srs)]
    tidy = aggregate(entries).set_index("column")
    half = 4.303 * np.std(srs, ddof=1) / math.sqrt(3)  # t(0.975, 2) = 4.303
    assert tidy.loc["sr", "value"] == pytest.approx(94.0)
    assert tidy.loc["sr", "ci_high"] - tidy.loc["sr", "value"] == pytest.approx(half, rel=1e-3)
    assert tidy.loc["sr", "n"] == 3
    assert tidy.loc["tl", "n"] == 2  # seed 0 had no success: TL over the two others


def test_aggregate_errors(tmp_path):
    good = summary(tmp_path / "a.csv", 90.0, 10.0, 5.0)
    with pytest.raises(TransnetError, match="two entries"):
        aggregate([Entry("table3", "fr079_d", "qmdpnet", "converged", 0, good)] * 2)
    with pytest.raises(TransnetError, match="needs the training log"):
        aggregate([Entry("table1", "grid10_d", "qmdpnet", "converged", 0, good)])
    with pytest.raises(TransnetError, match="no Expert row"):
        Entry("table2", "grid10_s_n2000", "expert", "converged", 0, good)
    with pytest.raises(TransnetError, match="snapshot"):
        Entry("table3", "fr079_d", "qmdpnet", "snapshot", 0, good)
    (tmp_path / "bad.csv").write_text("label,sr\nx,1\n")
    with pytest.raises(TransnetError, match="missing columns"):
        aggregate([Entry("table3", "fr079_d", "qmdpnet", "converged", 0, str(tmp_path / "bad.csv"))])
    (tmp_path / "log.csv").write_text("loss\n1.0\n")
    with pytest.raises(TransnetError, match="'epoch' column"):
        total_epochs(tmp_path / "log.csv")


def test_parse_entry():
    e = parse_entry("table=table1,domain=maze9_s,agent=transnet,group=snapshot,seed=3,summary=a/b.csv")
    assert (e.table, e.domain, e.agent, e.group, e.seed, e.summary, e.log) == \
        ("table1", "maze9_s", "transnet", "snapshot", 3, "a/b.csv", None)
    for bad in ("table=table1,domain=x", "table=table1,domain=x,agent=qmdpnet,group=converged,seed=a,summary=s",
                "table=table1,table=table2", "nonsense"):
        with pytest.raises(TransnetError, match="--entry"):
            parse_entry(bad)


# ---------------------------------------------------------------------------------------------------
# Rendering

def synthetic_tidy(ref: pd.DataFrame, seeds: int = 1, drop=()) -> pd.DataFrame:
    """The paper's numbers + 1 as reproduced values; `seeds` > 1 gives a +-0.5 interval."""
    df = ref.copy()
    df["value"] = df["value"] + 1
    df["ci_low"], df["ci_high"], df["n"], df["status"] = df["value"] - 0.5, df["value"] + 0.5, seeds, "done"
    keep = ~df.apply(lambda r: (r.table, r.domain, r.agent, r.column) in set(drop), axis=1)
    return df[keep][TIDY_COLUMNS].reset_index(drop=True)


def table_lines(tex: str) -> list[list[str]]:
    """Body lines of the tabular (those ending in \\\\ after the header), split into cells."""
    body = tex.split("\\midrule", 1)[1].split("\\bottomrule")[0]
    return [[c.strip() for c in line.strip().removesuffix("\\\\").split("&")]
            for line in body.splitlines() if line.strip().endswith("\\\\")]


@pytest.mark.parametrize("table, groups, agents, ncols", [
    ("table1", 5, 3, 11), ("table2", 3, 2, 5), ("table3", 6, 2, 5)])
def test_render_has_the_papers_structure(ref, table, groups, agents, ncols):
    tex = render_table(synthetic_tidy(ref), table, run="unit")
    layout = LAYOUTS[table]
    labels = re.findall(r"\\multirow\{(\d)\}\[2\]\{\*\}\{([^}]*)\}", tex)
    assert labels == [(str(agents), row_label(table, d)) for d, _ in layout.rows]
    if table == "table3":  # the paper's keys are our LIDAR ingestion, except the Hospital (authors' map only)
        assert labels[0][1] == "Intel Lab 101x99 D (LIDAR ingestion)" and labels[-1][1] == "Hospital 193x104 S (authors' map)"
    lines = table_lines(tex)
    assert len(lines) == groups * agents
    assert all(len(cells) == ncols for cells in lines)
    assert [cells[1] for cells in lines] == [label for _, label in layout.agents] * groups
    assert tex.count("\\midrule") == groups  # one under the header, one between groups
    assert tex.count("\\toprule") == 1 and tex.count("\\bottomrule") == 1
    assert tex.count("\\begin{tabular}") == tex.count("\\end{tabular}") == 1
    assert "--" not in "".join("".join(c[2:]) for c in lines)  # everything present


def test_render_number_formats_and_missing_cells(ref):
    tidy = synthetic_tidy(ref, drop={("table1", "maze9_s", "transnet", "conv_sr")})
    lines = table_lines(render_table(tidy, "table1"))
    grid_d_q = lines[1]  # Grid 10x10 D, QMDP-net: paper 248 | 100.0 | 7.5 | 0.2 | 1,420 | 100 | ...
    assert grid_d_q[2:] == ["249", "101.0", "8.5", "1.2", "1,421", "101", "82.7", "14.0", "8.1"]
    assert lines[0][2] == "" and lines[0][6:] == [""] * 5  # Expert: blank like the paper
    assert lines[8][3] == "--"  # Maze, TransNet, SR: missing
    maze_q = lines[7]
    assert maze_q[2] == "1,087"  # thousands separator


def test_render_shows_ci_with_several_seeds(ref):
    lines = table_lines(render_table(synthetic_tidy(ref, seeds=3), "table3"))
    assert lines[0][2:] == [r"41.0 $\pm$ 0.5", r"101.0 $\pm$ 0.5", r"7.6 $\pm$ 0.5"]
    assert format_cell(1420.0, 1400.0, 1440.0, 2, "snap_time") == r"1,420 $\pm$ 20"
    assert format_cell(math.nan, math.nan, math.nan, 0, "sr") == "--"


def test_render_empty_results_gives_dashes_and_reduced_sizes_keep_structure(ref):
    empty = pd.DataFrame(columns=TIDY_COLUMNS)
    for t in TABLES:
        lines = table_lines(render_table(empty, t))
        assert lines and all(c == "--" for cells in lines for c in cells[2:] if c)
    smoke = pd.DataFrame([("table2", f"grid10_s_n{n}", a, c, 50.0, 49.0, 51.0, 1, "done")
                          for n in (80, 20, 40) for a in ("qmdpnet", "transnet") for c in ("sr", "tl", "cr")],
                         columns=TIDY_COLUMNS)
    tex = render_table(smoke, "table2")
    assert re.findall(r"\\multirow\{2\}\[2\]\{\*\}\{(\d+)\}", tex) == ["20", "40", "80"]


def _compile_or_check(tex_files: list[Path], tmp_path: Path):
    doc = tmp_path / "doc.tex"
    doc.write_text("\\documentclass{article}\n\\usepackage{booktabs,multirow,longtable}\n\\begin{document}\n"
                   + "".join(f"\\input{{{p.name}}}\n" for p in tex_files) + "\\end{document}\n")
    pdflatex = shutil.which("pdflatex")
    if pdflatex:
        res = subprocess.run([pdflatex, "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=tmp_path,
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stdout[-2000:]
        return "compiled"
    # no LaTeX here: check that environments and braces balance
    for p in tex_files:
        text = re.sub(r"\\[{}%]", "", p.read_text())  # escaped characters
        text = re.sub(r"%.*$", "", text, flags=re.M)  # comments
        assert text.count("{") == text.count("}"), p.name
        begins = re.findall(r"\\begin\{(\w+)\}", text)
        ends = re.findall(r"\\end\{(\w+)\}", text)
        assert sorted(begins) == sorted(ends), p.name
    return "structure"


def test_render_cli_writes_tables_and_comparison(ref, tmp_path):
    tidy_path = tmp_path / "results.csv"
    write_tidy(synthetic_tidy(ref, seeds=2, drop={("table3", "fr079_s", "qmdpnet", "tl")}), tidy_path)
    out = tmp_path / "tables"
    assert cli.main(["render-tables", "--tidy", str(tidy_path), "--out-dir", str(out), "--run", "unit_test"]) == 0
    names = ["table1_main.tex", "table2_set_size.tex", "table3_realistic.tex",
             "comparison.csv", "comparison.md", "comparison.tex"]
    assert sorted(p.name for p in out.iterdir()) == sorted(names)
    cmp = pd.read_csv(out / "comparison.csv")
    assert len(cmp) == len(ref)
    md = (out / "comparison.md").read_text()
    assert md.count("\n| Table ") == len(ref) + 1  # + the header
    assert "unit\\_test" in (out / "table1_main.tex").read_text()
    _compile_or_check([out / n for n in names if n.endswith(".tex")], tmp_path / "tables")


def test_read_tidy_validates(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("table,domain\nx,y\n")
    with pytest.raises(TransnetError, match="columns"):
        read_tidy(p)
    assert cli.main(["render-tables", "--tidy", str(p), "--out-dir", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------------
# Comparison

def _tidy_rows(rows):
    return pd.DataFrame([(t, d, a, c, v, math.nan, math.nan, 1, "done") for t, d, a, c, v in rows], columns=TIDY_COLUMNS)


def test_compare_tolerance_flags(ref):
    # paper: Grid S QMDP-net conv SR 95.0, TL 15.1, CR 13.9; snapshot epoch 100; Time 3,993
    tidy = _tidy_rows([
        ("table1", "grid10_s", "qmdpnet", "conv_sr", 90.1),  # -4.9: within
        ("table1", "grid10_s", "qmdpnet", "conv_cr", 19.0),  # +5.1: outside
        ("table1", "grid10_s", "qmdpnet", "conv_tl", 17.3),  # +14.6 %: within
        ("table1", "grid10_s", "transnet", "conv_tl", 16.3),  # 14.1 -> +15.6 %: outside
        ("table1", "grid10_s", "qmdpnet", "snap_epochs", 100),  # exact
        ("table1", "grid10_s", "transnet", "snap_epochs", 60),  # paper 50
        ("table1", "grid10_s", "qmdpnet", "snap_time", 99999),  # no tolerance
    ])
    cmp = compare(tidy, ref).set_index(["table", "domain", "agent", "column"])

    def within(agent, column):
        return cmp.loc[("table1", "grid10_s", agent, column), "within"]

    assert within("qmdpnet", "conv_sr")
    assert not within("qmdpnet", "conv_cr")
    assert within("qmdpnet", "conv_tl")
    assert not within("transnet", "conv_tl")
    assert within("qmdpnet", "snap_epochs") and not within("transnet", "snap_epochs")
    assert pd.isna(within("qmdpnet", "snap_time"))
    assert pd.isna(within("transnet", "conv_sr"))  # not reproduced
    assert cmp.loc[("table1", "grid10_s", "qmdpnet", "conv_sr"), "diff"] == pytest.approx(-4.9)
    assert len(cmp) == len(ref)
    assert summary_counts(cmp.reset_index()) == (3, 6)
    # tighter tolerance flips the SR flag
    tight = compare(tidy, ref, Tolerance(sr=4.0)).set_index(["table", "domain", "agent", "column"])
    assert not tight.loc[("table1", "grid10_s", "qmdpnet", "conv_sr"), "within"]


def test_compare_reduced_table2_sizes_match_by_rank(ref):
    tidy = _tidy_rows([("table2", f"grid10_s_n{n}", "qmdpnet", "sr", v) for n, v in ((80, 97.0), (20, 71.0), (40, 95.5))])
    cmp = compare(tidy, ref)
    t2 = cmp[(cmp["table"] == "table2") & (cmp["agent"] == "qmdpnet") & (cmp["column"] == "sr")]
    assert list(zip(t2["domain"], t2["paper_domain"])) == [
        ("grid10_s_n20", "grid10_s_n2000"), ("grid10_s_n40", "grid10_s_n10000"), ("grid10_s_n80", "grid10_s_n50000")]
    assert list(t2["diff"].round(6)) == [0.6, 0.5, -0.2]
    assert "(paper: 2000)" in to_markdown(cmp)
    tex = render_comparison_tex(cmp)
    assert tex.count("\\\\\n") >= len(ref) and "$\\pm$" in tex


def both_sources_tidy(ref: pd.DataFrame) -> pd.DataFrame:
    """Table 3 as `table3.map_source: both` gives it: Intel and 079 on our ingestion (the paper's keys, value + 1)
    and on the authors' maps (`<map>_authors_<v>`, value + 2); the Hospital once (its only source)."""
    t3 = synthetic_tidy(ref)
    t3 = t3[t3["table"] == "table3"]
    extra = t3[~t3["domain"].str.startswith("hospital")].copy()
    extra["domain"] = extra["domain"].str.replace(r"_(?=[ds]$)", "_authors_", regex=True)
    extra["value"] += 1
    return pd.concat([t3, extra], ignore_index=True)


def test_table3_row_source():
    assert table3_row_source("intel_lab_authors_d") == ("intel_lab_d", "authors")
    assert table3_row_source("fr079_s") == ("fr079_s", "lidar")
    assert table3_row_source("hospital_d") == ("hospital_d", "authors")
    assert table3_row_source("intel_lab_coarse_s") == ("intel_lab_coarse_s", "lidar")
    assert table3_row_source("grid10_s_n2000") == ("grid10_s_n2000", "")
    assert row_label("table3", "fr079_authors_s") == "Building 079 145x57 S (authors' map)"
    assert row_label("table3", "office_authors_d") == "office D (authors' map)"


def test_table3_with_both_map_sources_names_each_rows_source(ref):
    tidy = both_sources_tidy(ref)
    tex = render_table(tidy, "table3")
    labels = [label for _, label in re.findall(r"\\multirow\{(\d)\}\[2\]\{\*\}\{([^}]*)\}", tex)]
    assert labels == ["Intel Lab 101x99 D (LIDAR ingestion)", "Intel Lab 101x99 D (authors' map)",
                      "Intel Lab 101x99 S (LIDAR ingestion)", "Intel Lab 101x99 S (authors' map)",
                      "Building 079 145x57 D (LIDAR ingestion)", "Building 079 145x57 D (authors' map)",
                      "Building 079 145x57 S (LIDAR ingestion)", "Building 079 145x57 S (authors' map)",
                      "Hospital 193x104 D (authors' map)", "Hospital 193x104 S (authors' map)"]
    lines = table_lines(tex)
    assert lines[0][2] == "41.0" and lines[2][2] == "42.0"  # Intel D QMDP-Net SR: paper 40.0, +1 / +2
    # the comparison: each paper cell of Intel and 079 twice, once per source, both against the paper's row
    cmp = compare(tidy, ref)
    t3 = cmp[cmp["table"] == "table3"]
    assert len(t3) == 36 + 24 and t3["paper"].notna().all()
    assert sorted(t3.groupby("map_source").size().items()) == [("authors", 36), ("lidar", 24)]
    authors = t3[t3["domain"] == "intel_lab_authors_d"]
    assert set(authors["paper_domain"]) == {"intel_lab_d"} and set(authors["map_source"]) == {"authors"}
    assert list(authors["diff"].round(6)) == [2.0] * 6
    assert (cmp.loc[cmp["table"] != "table3", "map_source"] == "").all()
    md = to_markdown(cmp)
    assert "| Table 3 | Intel Lab 101x99 D (authors' map) | QMDP-Net | sr | 40.0 | 42.0 " in md
    assert "| Table 3 | Intel Lab 101x99 D (LIDAR ingestion) | QMDP-Net | sr | 40.0 | 41.0 " in md
    assert "(paper:" not in md


def test_table3_authors_only_replaces_the_paper_rows(ref):
    tidy = both_sources_tidy(ref)
    tidy = tidy[tidy["domain"].str.contains("authors") | tidy["domain"].str.startswith("hospital")]
    labels = re.findall(r"\\multirow\{2\}\[2\]\{\*\}\{([^}]*)\}", render_table(tidy, "table3"))
    assert len(labels) == 6 and all(label.endswith("(authors' map)") for label in labels)
    cmp = compare(tidy, ref)
    t3 = cmp[cmp["table"] == "table3"]
    assert len(t3) == 36 and t3["reproduced"].notna().all() and set(t3["map_source"]) == {"authors"}
    # nothing reproduced: the paper's rows with dashes and no source
    empty = render_table(pd.DataFrame(columns=TIDY_COLUMNS), "table3")
    assert re.findall(r"\\multirow\{2\}\[2\]\{\*\}\{([^}]*)\}", empty) == [l for _, l in LAYOUTS["table3"].rows]


# ---------------------------------------------------------------------------------------------------
# The aggregate CLI

def test_aggregate_cli(tmp_path):
    s = summary(tmp_path / "a.csv", 90.0, 10.0, 5.0)
    out = tmp_path / "tables" / "results.csv"
    args = ["aggregate", "--out", str(out), "--entry",
            f"table=table3,domain=fr079_d,agent=transnet,group=converged,seed=0,summary={s}"]
    assert cli.main(args) == 0
    tidy = read_tidy(out)
    assert list(tidy["column"]) == ["sr", "tl", "cr"] and list(tidy["value"]) == [90.0, 10.0, 5.0]
    bad = tmp_path / "bad.csv"
    assert cli.main(["aggregate", "--out", str(bad), "--entry", "table=tableX"]) == 2
    assert not bad.exists()
