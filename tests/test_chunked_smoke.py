"""The smoke DAG in chunks, with a fresh clone between them, ends with the bytes of one uninterrupted run.

* a copy of this checkout (tracked and untracked files, as a fresh commit) is cloned into A;
* chunk 1 in A (`workflow/chunk.sh` with ``stop_after_epochs=1``): every training job stops after its
  first of two epochs, datasets, scenario sets and the Expert rows finish; `store save` writes
  paper_tables/smoke/, which A commits;
* B is a fresh clone of A (fresh mtimes, no results/, no .snakemake/); chunk 2 in B restores, resumes the
  14 training runs at epoch 2, redoes no finished job and completes the run;
* C is a fresh clone of B after its commit: restoring leaves Snakemake no training or evaluation to do.

Weights (every tensor of best.pt and of the table snapshots), logs, evaluation summaries and episodes, and
the tables are compared with the uninterrupted run of the `smoke_run` fixture (conftest.py). Wall-clock
seconds are the one thing that cannot agree between two runs (log ``seconds``, a checkpoint's and a
summary's ``train_seconds``, Table 1's "Time (s)" column): they are masked, everything else is compared
byte for byte. A few minutes on 2 cores (TRANSNET_SKIP_SMOKE=1 or TRANSNET_SKIP_CHUNKS=1 skips it).
"""

from __future__ import annotations

import csv
import io
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

from conftest import RADISH, ROOT
from transnet.tables.render import mask_wall_clock

pytestmark = [
    pytest.mark.slow,
    pytest.mark.shared,
    pytest.mark.skipif(os.environ.get("TRANSNET_SKIP_SMOKE") == "1" or os.environ.get("TRANSNET_SKIP_CHUNKS") == "1",
                       reason="TRANSNET_SKIP_SMOKE=1 or TRANSNET_SKIP_CHUNKS=1"),
]
GIT = ["git", "-c", "user.name=chunk test", "-c", "user.email=chunk@test", "-c", "init.defaultBranch=main"]
CONFIG = "workflow/configs/smoke.yaml"
TRAIN_RUNS = 14


def git(*args: str, cwd: Path) -> str:
    return subprocess.run([*GIT, *args], cwd=cwd, check=True, capture_output=True, text=True).stdout


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("TRANSNET_")}
    e["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), e.get("PATH", "")])
    e["SNAKEMAKE_ARGS"] = "-j2"
    return e


def chunk(repo: Path, *items: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "workflow/chunk.sh", CONFIG, "none", f"radish_dir={RADISH}", *items], cwd=repo,
                          env=env(), capture_output=True, text=True, timeout=1500)


def commit_store(repo: Path, message: str) -> None:
    git("add", "paper_tables/smoke", cwd=repo)
    git("commit", "-q", "-m", message, cwd=repo)


def manifest(repo: Path) -> pd.DataFrame:
    return pd.read_csv(repo / "paper_tables/smoke/state/manifest.csv")


def jobs_run(output: str) -> set[str]:
    return set(re.findall(r"^(?:local)?rule (\w+):$", output, flags=re.M))


@pytest.fixture(scope="module")
def chunked(tmp_path_factory) -> dict:
    if not RADISH.is_dir():
        pytest.skip(f"{RADISH} not found: the realistic maps need the shared Radish images")
    if shutil.which("git") is None:
        pytest.skip("git not found")
    tmp = tmp_path_factory.mktemp("chunks")
    src = tmp / "src"  # this checkout as it is (committed or not), as one commit
    listed = git("ls-files", "-z", "--cached", "--others", "--exclude-standard", cwd=ROOT).split("\0")
    for rel in filter(None, listed):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    shutil.rmtree(src / "paper_tables" / "smoke", ignore_errors=True)
    git("init", "-q", cwd=src)
    git("add", "-A", cwd=src)
    git("commit", "-q", "-m", "checkout under test", cwd=src)

    out = {}
    a = tmp / "A"
    git("clone", "-q", str(src), str(a), cwd=tmp)
    out["chunk1"] = chunk(a, "stop_after_epochs=1")
    out["manifest1"] = manifest(a)
    out["table1_after_chunk1"] = (a / "paper_tables/smoke/table1_main.tex").read_text()
    commit_store(a, "chunk 1")

    b = tmp / "B"
    git("clone", "-q", str(a), str(b), cwd=tmp)
    assert not (b / "results").exists()
    out["chunk2"] = chunk(b)
    out["manifest2"] = manifest(b)
    commit_store(b, "chunk 2")

    c = tmp / "C"
    git("clone", "-q", str(b), str(c), cwd=tmp)
    # the target goes first: after --config every further word would be read as a config entry
    smk = [sys.executable, "-m", "snakemake", "-j2", "--configfile", CONFIG, "--config", f"radish_dir={RADISH}"]
    steps = [smk[:3] + ["inputs"] + smk[3:], [sys.executable, "-m", "transnet", "store", "restore", "--run", "smoke"],
             smk[:3] + ["-n", "all"] + smk[3:]]
    out["chunk3"] = [subprocess.run(s, cwd=c, env=env(), capture_output=True, text=True, timeout=900) for s in steps]
    out["A"], out["B"] = a, b
    return out


def test_chunk1_stops_every_training_job_mid_run_and_saves_its_state(chunked):
    res = chunked["chunk1"]
    assert res.returncode != 0, "chunk 1 should leave the run unfinished"
    assert "store save: paper_tables/smoke: 0 finished and 14 unfinished training runs" in res.stdout, res.stderr[-3000:]
    m = chunked["manifest1"]
    train = m[m["kind"] == "train"]
    assert train["job"].nunique() == TRAIN_RUNS and set(train["status"]) == {"unfinished"} and set(train["epochs"]) == {1}
    assert set(m[m["kind"] == "eval"]["job"]) == {f"eval/{d}/expert" for d in
                                                  ("grid10_d", "grid10_s", "maze9_s", "dynmaze_v1", "dynmaze_v2")}
    assert not train["file"].str.contains("best.pt").any()
    tex = chunked["table1_after_chunk1"]
    assert "pending" in tex and re.search(r"& Expert & +& [\d.]+ &", tex)  # Expert rows finished, networks pending
    a = chunked["A"]
    assert max(p.stat().st_size for p in (a / "paper_tables").rglob("*") if p.is_file()) <= 1 << 20
    sessions = pd.read_csv(a / "paper_tables/smoke/state/models/grid10_d/qmdpnet/n40/s0/sessions.csv")
    assert list(sessions["status"]) == ["paused"] and list(sessions["epoch_end"]) == [1]


def test_chunk2_on_a_fresh_clone_resumes_and_redoes_nothing(chunked):
    res = chunked["chunk2"]
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    ran = jobs_run(res.stdout + res.stderr)
    assert "evaluate_expert" not in ran  # finished in chunk 1, restored
    assert {"generate_dataset", "train_policy", "evaluate_policy", "render_tables"} <= ran
    assert "store restore: results/smoke: 19 jobs restored" in res.stdout
    b = chunked["B"]
    logs = list((b / "results/smoke/logs/train").rglob("*.log"))
    assert len(logs) == TRAIN_RUNS and all("resuming after epoch 1" in p.read_text() for p in logs)
    m = chunked["manifest2"]
    assert set(m[m["kind"] == "train"]["status"]) == {"finished"}
    assert "pending" not in (b / "paper_tables/smoke/table1_main.tex").read_text()
    sessions = pd.read_csv(b / "paper_tables/smoke/state/models/grid10_d/qmdpnet/n40/s0/sessions.csv")
    assert list(sessions["status"]) == ["paused", "finished"] and list(sessions["epoch_end"]) == [1, 2]


def test_a_fresh_clone_of_the_finished_run_has_nothing_to_redo(chunked):
    regenerate, restore, dry = chunked["chunk3"]
    assert regenerate.returncode == 0 and restore.returncode == 0, regenerate.stderr[-2000:] + restore.stderr[-2000:]
    assert dry.returncode == 0, dry.stderr[-3000:]
    stats = dry.stdout.split("Job stats:")[1].split("Reasons:")[0]
    rules = set(re.findall(r"^(\w+)\s+\d+$", stats, flags=re.M)) - {"total"}
    assert rules and all(r.startswith("plot_") or r in ("aggregate_results", "render_tables", "all") for r in rules), stats


# --- byte for byte against the uninterrupted run ------------------------------------------------------

def _weights(path: Path) -> tuple:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    tensors = {k: (str(v.dtype), tuple(v.shape), v.numpy().tobytes()) for k, v in ck["state_dict"].items()}
    return tensors, ck["epoch"], ck["kind"], ck["model_config"]


def _csv_without(path: Path, *columns: str) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: v for k, v in r.items() if k not in columns} for r in rows]


def test_weights_logs_and_evaluations_equal_one_uninterrupted_run(chunked, smoke_run):
    one, chunks = smoke_run / "results/smoke", chunked["B"] / "results/smoke"
    bests = sorted(p.relative_to(one) for p in one.glob("models/**/best.pt"))
    assert len(bests) == TRAIN_RUNS
    for rel in bests:
        assert _weights(chunks / rel) == _weights(one / rel), rel
        assert _csv_without(chunks / rel.parent / "log.csv", "seconds") == _csv_without(one / rel.parent / "log.csv",
                                                                                       "seconds")
    snapshots = sorted(p.relative_to(one) for p in one.glob("models/**/snapshots/epoch_*.pt"))
    assert snapshots and all(_weights(chunks / rel) == _weights(one / rel) for rel in snapshots)
    summaries = sorted(p.relative_to(one) for p in one.glob("eval/**/summary.csv"))
    assert len(summaries) == 5 + 44  # 5 expert rows, 44 network evaluations (smoke: Table 3 on both map sources)
    for rel in summaries:
        assert _csv_without(chunks / rel, "train_seconds") == _csv_without(one / rel, "train_seconds"), rel
        episodes = rel.parent / "episodes.csv"
        assert (chunks / episodes).read_bytes() == (one / episodes).read_bytes(), episodes


@pytest.mark.parametrize("name", ["table1_main.tex", "table2_set_size.tex", "table3_realistic.tex", "comparison.md",
                                  "comparison.csv", "results.csv"])
def test_tables_equal_one_uninterrupted_run(chunked, smoke_run, name):
    committed = chunked["B"] / "paper_tables/smoke" / name
    rendered = chunked["B"] / "results/smoke/tables" / name
    assert committed.read_bytes() == rendered.read_bytes()  # the committed tables are the run's own, no pending
    one = (smoke_run / "results/smoke/tables" / name).read_text()
    if name in ("table2_set_size.tex", "table3_realistic.tex"):
        assert committed.read_text() == one
    else:
        assert mask_wall_clock(name, committed.read_text()) == mask_wall_clock(name, one)
