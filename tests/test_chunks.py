"""Chunked runs: training stops between epochs at a deadline, `store save|restore`, tables with `pending` cells.

The end-to-end test (two chunks of the smoke DAG with a fresh clone in between, against one uninterrupted
run) is in tests/test_chunked_smoke.py.
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from test_training import assert_same_weights, make_dataset, read_log
from transnet.cli import main as cli_main
from transnet.deadline import PAUSED, parse_deadline
from transnet.tables.aggregate import Entry, aggregate
from transnet.tables.compare import compare, to_markdown
from transnet.tables.reference import read_reference
from transnet.tables.render import render_table
from transnet.training.checkpoint import load_checkpoint, load_torch


@pytest.fixture(autouse=True)
def _restore_process_state(monkeypatch):
    threads, torch_state = torch.get_num_threads(), torch.get_rng_state()
    monkeypatch.delenv("TRANSNET_DEADLINE", raising=False)
    monkeypatch.delenv("TRANSNET_STOP_AFTER_EPOCHS", raising=False)
    yield
    torch.set_num_threads(threads)
    torch.set_rng_state(torch_state)


def train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--model", "transnet", "--seed", "1", "--max-epochs", "5",
            "--snapshot-every", "2", "--hidden", "8", "--k", "3", "--batch-size", "8", "--patience-first", "2",
            "--patience-rest", "1", "--max-decays", "3", "--threads", "1", "--device", "cpu", "--no-progress",
            "--out-dir", str(out), *extra]


def sessions(run_dir: Path) -> list[dict]:
    with open(run_dir / "sessions.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One uninterrupted run and one stopped after 2 epochs (not resumed): (data, full, paused)."""
    d = tmp_path_factory.mktemp("runs")
    data = make_dataset(d / "train.npz")
    assert cli_main(train_args(data, d / "full")) == 0
    assert cli_main(train_args(data, d / "paused", "--stop-after-epochs", "2")) == PAUSED
    return data, d / "full", d / "paused"


def test_stop_after_epochs_pauses_and_a_rerun_ends_as_one_run(runs, tmp_path, capsys):
    data, full, paused = runs
    assert len(read_log(paused)) == 2 and load_torch(paused / "resume/state.pt")["epoch"] == 2
    assert sessions(paused)[-1]["status"] == "paused"
    resumed = tmp_path / "resumed"
    import shutil

    shutil.copytree(paused, resumed)
    for p in ("best.pt", "log.csv"):  # what Snakemake deletes after the failed (paused) job
        (resumed / p).unlink()
    shutil.rmtree(resumed / "snapshots")
    os.environ["TRANSNET_STOP_AFTER_EPOCHS"] = "2"  # the environment is the rule's way in
    assert cli_main(train_args(data, resumed)) == PAUSED
    assert "stopped after epoch 4 of at most 5 (--stop-after-epochs 2)" in capsys.readouterr().err
    del os.environ["TRANSNET_STOP_AFTER_EPOCHS"]
    assert cli_main(train_args(data, resumed)) == 0
    assert read_log(resumed) == read_log(full)
    for name in ("best.pt", "snapshots/epoch_0002.pt", "snapshots/epoch_0004.pt"):
        assert_same_weights(load_checkpoint(resumed / name)["state_dict"], load_checkpoint(full / name)["state_dict"])
    rows = sessions(resumed)
    assert [(r["epoch_start"], r["epoch_end"], r["status"]) for r in rows] == [
        ("0", "2", "paused"), ("2", "4", "paused"), ("4", "5", "finished")]
    assert all(r["threads"] == "1" and r["cpu"] and r["commit"] and float(r["wall_seconds"]) >= 0 for r in rows)
    assert cli_main(train_args(data, resumed, "--stop-after-epochs", "1")) == 0  # finished: nothing to stop
    assert len(sessions(resumed)) == 3


def test_a_passed_deadline_stops_training_before_its_first_epoch(runs, tmp_path, capsys):
    data, _, _ = runs
    assert cli_main(train_args(data, tmp_path / "late", "--deadline", str(time.time() - 1))) == PAUSED
    assert "stopped after epoch 0" in capsys.readouterr().err
    assert not (tmp_path / "late" / "resume" / "state.pt").exists()
    assert cli_main(train_args(data, tmp_path / "late", "--deadline", "1h")) == 0  # far enough: runs to the end
    assert cli_main(train_args(data, tmp_path / "late", "--deadline", "soon")) == 2


def test_other_commands_do_not_start_after_the_deadline(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TRANSNET_DEADLINE", str(time.time() - 1))
    out = tmp_path / "d.npz"
    assert cli_main(["generate", "--domain", "grid10_d", "--split", "train", "--envs", "2", "--per-env", "1",
                     "--seed", "0", "--out", str(out)]) == PAUSED
    assert "deadline" in capsys.readouterr().err and not out.exists()
    monkeypatch.setenv("TRANSNET_DEADLINE", "later")
    assert cli_main(["generate", "--domain", "grid10_d", "--split", "train", "--envs", "2", "--per-env", "1",
                     "--seed", "0", "--out", str(out)]) == 2


def test_parse_deadline():
    assert parse_deadline("90m", now=1000.0) == 1000.0 + 5400
    assert parse_deadline("2h", now=0.0) == 7200 and parse_deadline("1.5d", now=0.0) == 129600
    assert parse_deadline("1797469567") == 1797469567.0 and parse_deadline(12.5) == 12.5


# --- store ------------------------------------------------------------------------------------------

def results_tree(runs, root: Path) -> Path:
    """results/RUN with a finished and an unfinished training run and two evaluations."""
    import shutil

    _, full, paused = runs
    res = root / "results" / "unit"
    shutil.copytree(full, res / "models/grid10_d/transnet/n40/s0")
    shutil.copytree(paused, res / "models/grid10_d/qmdpnet/n40/s0")
    for rel in ("eval/grid10_d/expert", "eval/grid10_d/grid10_d/transnet/n40/s0/best"):
        (res / rel).mkdir(parents=True)
        (res / rel / "summary.csv").write_text(f"summary of {rel}\n")
        (res / rel / "episodes.csv").write_text("episodes\n" * 3)
    (res / "eval/grid10_d/grid10_d/qmdpnet/n40/s0/best").mkdir(parents=True)
    (res / "eval/grid10_d/grid10_d/qmdpnet/n40/s0/best/episodes.csv").write_text("unfinished: no summary\n")
    (res / "pending").mkdir()
    (res / "pending" / "table1_main.tex").write_text("pending table\n")
    return res


def files_under(d: Path) -> set[str]:
    return {p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file()}


@pytest.fixture
def config_yaml(tmp_path) -> Path:
    p = tmp_path / "unit.yaml"
    p.write_text("run: unit\ntrain:\n  snapshot_epoch: {qmdpnet: 2, transnet: 2}\n"
                 "  snapshot_epoch_by_domain: {dynmaze_v2: {qmdpnet: 4, transnet: 2}}\n")
    return p


def test_store_save_keeps_what_a_later_chunk_needs(runs, tmp_path, config_yaml, capsys):
    res = results_tree(runs, tmp_path)
    store = tmp_path / "paper_tables" / "unit"
    args = ["store", "save", "--run", "unit", "--results", str(res), "--store", str(store),
            "--configfile", str(config_yaml)]
    assert cli_main(args) == 0
    assert "1 finished and 1 unfinished training runs, 2 evaluations" in capsys.readouterr().out
    state = store / "state"
    fin, unf = "models/grid10_d/transnet/n40/s0", "models/grid10_d/qmdpnet/n40/s0"
    # the table snapshots (every configured snapshot epoch), not every snapshot
    assert files_under(state / fin) == {"config.json", "log.csv", "best.pt", "snapshots/epoch_0002.pt",
                                        "snapshots/epoch_0004.pt", "sessions.csv"}
    assert files_under(state / unf) == {"config.json", "resume/state.pt", "resume/snapshots/epoch_0002.pt",
                                        "sessions.csv"}
    assert files_under(state / "eval") == {"grid10_d/expert/summary.csv", "grid10_d/expert/episodes.csv",
                                           "grid10_d/grid10_d/transnet/n40/s0/best/summary.csv",
                                           "grid10_d/grid10_d/transnet/n40/s0/best/episodes.csv"}
    assert (store / "table1_main.tex").read_text() == "pending table\n"
    assert max(p.stat().st_size for p in store.rglob("*") if p.is_file()) < 1 << 20
    manifest = pd.read_csv(state / "manifest.csv")
    assert set(manifest["status"]) == {"finished", "unfinished"} and len(manifest) == 14

    # a later save from a machine that has less never goes backwards
    import shutil

    shutil.rmtree(res / fin)
    shutil.copytree(runs[2], res / fin)  # an unfinished copy where the store has a finished run
    assert cli_main(args) == 0
    assert "stored finished run (5 epochs) is further than the local one; kept" in capsys.readouterr().out
    assert (state / fin / "best.pt").is_file() and not (state / fin / "resume").exists()
    # an unfinished job that finished since: its resume state leaves the store
    shutil.rmtree(res / unf)
    shutil.copytree(runs[1], res / unf)
    assert cli_main(args) == 0
    assert not (state / unf / "resume").exists() and (state / unf / "best.pt").is_file()


def test_store_restore_into_a_fresh_checkout(runs, tmp_path, config_yaml, capsys):
    res = results_tree(runs, tmp_path / "a")
    store = tmp_path / "store"
    assert cli_main(["store", "save", "--run", "unit", "--results", str(res), "--store", str(store),
                     "--configfile", str(config_yaml)]) == 0
    fresh = tmp_path / "b" / "results" / "unit"
    (fresh / "data").mkdir(parents=True)
    (fresh / "data" / "train.npz").write_text("regenerated before the restore")
    assert cli_main(["store", "restore", "--run", "unit", "--results", str(fresh), "--store", str(store)]) == 0
    assert "4 jobs restored, 0 kept" in capsys.readouterr().out
    assert files_under(fresh) == files_under(store / "state") - {"manifest.csv"} | {"data/train.npz"}
    restored = [p for p in fresh.rglob("*") if "data" not in p.parts]
    assert len({p.stat().st_mtime for p in restored}) == 1  # one time: no restored file is newer than another
    assert min(p.stat().st_mtime for p in restored) >= (fresh / "data" / "train.npz").stat().st_mtime
    fin = "models/grid10_d/transnet/n40/s0/best.pt"
    assert (fresh / fin).read_bytes() == (res / fin).read_bytes()
    # again: everything is here already
    assert cli_main(["store", "restore", "--run", "unit", "--results", str(fresh), "--store", str(store)]) == 0
    assert "0 jobs restored, 4 kept" in capsys.readouterr().out


def test_store_errors_are_one_line(runs, tmp_path, config_yaml, capsys):
    base = ["--run", "unit", "--store", str(tmp_path / "store")]
    assert cli_main(["store", "restore", *base, "--results", str(tmp_path / "r")]) == 0  # nothing stored yet
    assert "nothing stored yet" in capsys.readouterr().out
    assert cli_main(["store", "save", *base, "--results", str(tmp_path / "none"), "--configfile", str(config_yaml)]) == 2
    assert capsys.readouterr().err.strip().endswith("not found; nothing to save")
    res = results_tree(runs, tmp_path)
    assert cli_main(["store", "save", *base, "--results", str(res), "--configfile", str(tmp_path / "x.yaml")]) == 2
    assert "config not found" in capsys.readouterr().err
    assert cli_main(["store", "save", *base, "--results", str(res), "--configfile", str(config_yaml),
                     "--max-bytes", "1000"]) == 2
    err = capsys.readouterr().err
    assert "over --max-bytes 1000; not saved" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "store").exists()
    assert cli_main(["store", "save", *base, "--results", str(res), "--configfile", str(config_yaml)]) == 0
    victim = tmp_path / "store/state/models/grid10_d/transnet/n40/s0/best.pt"
    victim.write_bytes(b"version https://git-lfs.github.com/spec/v1\n")
    capsys.readouterr()
    assert cli_main(["store", "restore", *base, "--results", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert "size or sha256 differs" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r2").exists()


# --- pending tables ---------------------------------------------------------------------------------

def _summary(path: Path, sr: float) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("label,agent,domain,checkpoint,epoch,train_seconds,n,sr,sr_ci_low,sr_ci_high,tl,tl_ci_low,"
                    f"tl_ci_high,cr,cr_ci_low,cr_ci_high\nx,network,grid10_d,best,2,1.5,10,{sr},{sr - 1},{sr + 1},"
                    "9.0,8.0,10.0,1.0,0.5,1.5\n")
    return str(path)


def test_unfinished_cells_read_pending_never_a_partial_number(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("epoch\n1\n2\n")
    entries = [
        Entry("table1", "grid10_d", "expert", "converged", 0, _summary(tmp_path / "e.csv", 90.0)),
        Entry("table1", "grid10_d", "qmdpnet", "converged", 0, _summary(tmp_path / "q0.csv", 80.0), str(log)),
        Entry("table1", "grid10_d", "qmdpnet", "snapshot", 0, str(tmp_path / "not_yet.csv")),
        # TransNet: seed 0 done, seed 1 not: the cell is pending, not seed 0's number
        Entry("table1", "grid10_d", "transnet", "converged", 0, _summary(tmp_path / "t0.csv", 70.0), str(log)),
        Entry("table1", "grid10_d", "transnet", "converged", 1, str(tmp_path / "t1.csv"), str(tmp_path / "log1.csv")),
        Entry("table2", "grid10_s_n2000", "qmdpnet", "converged", 0, str(tmp_path / "t2.csv")),
    ]
    with pytest.raises(Exception, match="file not found"):
        aggregate(entries)  # the workflow's own aggregate rule stays strict
    tidy = aggregate(entries, allow_pending=True)
    status = tidy.set_index(["table", "agent", "column"])["status"]
    assert status[("table1", "qmdpnet", "conv_sr")] == "done" and status[("table1", "qmdpnet", "snap_sr")] == "pending"
    assert (tidy[tidy["agent"] == "transnet"]["status"] == "pending").all()
    assert tidy[tidy["status"] == "pending"]["value"].isna().all()

    tex = render_table(tidy, "table1")
    row = lambda label: next(line for line in tex.splitlines() if label in line and "&" in line)  # noqa: E731
    q = [c.strip().removesuffix("\\\\").strip() for c in row("QMDP-net").split("&")]
    assert q[2:] == ["2", "80.0", "9.0", "1.0", "pending", "pending", "pending", "pending", "pending"]
    t = [c.strip().removesuffix("\\\\").strip() for c in row("TransNet").split("&")]
    assert t[2:] == ["pending"] * 4 + ["--"] * 5  # TransNet's snapshot has no entry at all: not pending
    assert "70.0" not in tex
    assert "pending" in render_table(tidy, "table2") and "pending" not in render_table(tidy, "table3")

    cmp = compare(tidy, read_reference())
    by = cmp.set_index(["table", "domain", "agent", "column"])
    assert by.loc[("table1", "grid10_d", "transnet", "conv_sr"), "status"] == "pending"
    assert pd.isna(by.loc[("table1", "grid10_d", "transnet", "conv_sr"), "reproduced"])
    assert pd.isna(by.loc[("table1", "grid10_d", "transnet", "conv_sr"), "within"])
    md = to_markdown(cmp)
    assert "| Table 1 | Grid 10x10 D | TransNet | conv_sr | 100.0 | pending | -- |" in md
    assert "`pending` = its job has not finished (12 cells)" in md
    done = aggregate(entries[:2])
    assert "pending" not in to_markdown(compare(done, read_reference()))
