"""The smoke DAG through a live SLURM cluster (workflow/profiles/slurm): same tables as the local run.

Runs ``snakemake --profile workflow/profiles/slurm --configfile workflow/configs/smoke.yaml`` (in a temporary
``--directory``) and checks that every job of the DAG with a command went through sbatch (``sacct``: one
COMPLETED job per DAG job, per rule) and that ``results.csv`` and the three ``.tex`` tables are byte-identical
to those of the local run (fixture ``smoke_run``, shared with tests/test_smoke_dag.py) but for the wall-clock
seconds (Table 1's Time (s), masked as in tests/test_chunked_smoke.py), and every ``episodes.csv`` byte for byte.
The checks are those of
``workflow/profiles/slurm/try_smoke.py``, the script to try it by hand.

Skipped, with the reason, where ``sbatch`` does not answer (no SLURM: CI) or the executor plugin is missing;
``sudo workflow/profiles/slurm/local-cluster.sh`` sets up a one-node cluster on a Debian machine. Also skipped
with ``TRANSNET_SKIP_SMOKE=1``. Through the 2-CPU test cluster it takes tens of minutes (README, "Cluster and GPU").
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RADISH = ROOT.parent / "shared" / "radish"

_spec = importlib.util.spec_from_file_location("try_smoke", ROOT / "workflow" / "profiles" / "slurm" / "try_smoke.py")
try_smoke = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(try_smoke)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.shared,
    pytest.mark.skipif(os.environ.get("TRANSNET_SKIP_SMOKE") == "1", reason="TRANSNET_SKIP_SMOKE=1"),
]


NO_CLUSTER = try_smoke.no_cluster_reason()  # None where sbatch answers and the plugin is installed


def test_sacct_comment_names_the_rule():
    assert try_smoke.rule_of("rule_train_policy_wildcards_grid10_d_qmdpnet_40_0") == "train_policy"
    assert try_smoke.rule_of("rule_render_tables") == "render_tables"


def test_only_the_wall_clock_seconds_are_masked():
    row = "          & QMDP-net & 2 & 0.0 & -- & 0.0 & 4 & 2 & 0.0 & -- & 0.0 \\\\"
    assert try_smoke.mask_wall_clock("table1_main.tex", row) == try_smoke.mask_wall_clock("table1_main.tex", row.replace("& 4 &", "& 2 &"))
    assert try_smoke.mask_wall_clock("table1_main.tex", row) != try_smoke.mask_wall_clock("table1_main.tex", row.replace("& 2 & 0.0", "& 2 & 9.9", 1))
    csv = "table1,grid10_d,qmdpnet,snap_time,4.4,,,1,done\ntable1,grid10_d,qmdpnet,snap_sr,0.0,,,1,done"
    assert try_smoke.mask_wall_clock("results.csv", csv) == "table1,grid10_d,qmdpnet,snap_sr,0.0,,,1,done"


def test_dag_job_counts_reads_the_first_job_stats_table():
    log = "Building DAG of jobs...\nJob stats:\njob      count\n-----  -------\nall          1\ntrain_policy  14\ntotal  15\n\nmore"
    assert try_smoke.dag_job_counts(log) == {"all": 1, "train_policy": 14}


@pytest.mark.skipif(NO_CLUSTER is not None, reason=f"no live SLURM cluster: {NO_CLUSTER}")
def test_smoke_dag_through_slurm_gives_the_local_tables(smoke_run, tmp_path):
    work = tmp_path / "slurm"
    log = tmp_path / "slurm.log"
    rc, wall = try_smoke.snakemake(try_smoke.slurm_smoke_args(work, RADISH), log)
    print(f"smoke DAG through SLURM: {wall:.0f} s wall (log {log})")
    text = log.read_text()
    assert rc == 0, text[-4000:]
    jobs = try_smoke.sacct_jobs(work)
    assert try_smoke.check_scheduler_saw_every_job(text, jobs) == []
    assert len(jobs) == sum(try_smoke.dag_job_counts(text).values()) - 1  # all but the target rule `all`
    assert try_smoke.differing_tables(work, smoke_run) == []
    n_episodes, bad = try_smoke.differing_episodes(work, smoke_run)
    assert n_episodes == 5 + 44 and bad == []
    # what sbatch received: the profile's threads, the config's mem_mb / runtime_min, the cpu partition
    res = try_smoke.resources_by_rule(jobs)
    assert res["train_policy"] == {("cpu", "1", "2000M", "00:05:00")}
    assert res["generate_dataset"] == {("cpu", "2", "1000M", "00:05:00")}
