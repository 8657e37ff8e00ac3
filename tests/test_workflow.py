"""The Snakemake workflow: configs validate, every config builds a DAG of the expected shape, lint is clean.

Snakemake runs on a temporary copy of the workflow (Snakefile, workflow/, paper_tables/, maps/), so the
tests never touch results/ or .snakemake/ of the checkout. Map specs that the maps stage has not
committed yet are replaced by placeholders in the copy (a dry run only needs the files to exist).
"""

from __future__ import annotations

import copy
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "workflow" / "configs"
SCHEMA = ROOT / "workflow" / "schemas" / "config.schema.yaml"
MAPS = ("intel_lab", "fr079", "hospital")

# Jobs per rule of the paper config (SPEC §3, §5-§7; seeds [0, 1, 2], table2.seeds [0]):
#   train: 5 Table 1 domains x 2 networks x 3 seeds + 2 extra Table 2 sizes x 2 networks x 1 seed (2,000 envs
#   reuses Table 1's seed 0);
#   data: (grid10_d, grid10_s, maze9_s (also trains V1), dynmaze_v2) x 3 seeds + grid10_s x 2 extra sizes;
#   scenarios: 5 domains + 3 maps x D/S; networks evaluated: Table 1 5 x 2 x (converged + snapshot) x 3 seeds,
#   Table 2 2 x 2 extra, Table 3 6 x 2 x 3 seeds.
PAPER_JOBS = {"ingest_map": 3, "generate_dataset": 14, "generate_scenarios": 11, "train_policy": 34,
              "evaluate_expert": 5, "evaluate_policy": 100, "aggregate_results": 1, "render_tables": 1, "all": 1}
# The same experiments on one seed (quick, smoke: seeds [0], table2.seeds null): 14 trainings, 6 datasets,
# 36 network evaluations.
ONE_SEED_JOBS = dict(PAPER_JOBS, generate_dataset=6, train_policy=14, evaluate_policy=36)
# table3.map_source both (smoke): Intel and 079 twice (LIDAR ingestion and the authors' map), the Hospital once
# (its only source): 2 more maps, 4 more scenario sets, 4 x 2 more Table 3 evaluations.
BOTH_JOBS = dict(ONE_SEED_JOBS, ingest_map=5, generate_scenarios=15, evaluate_policy=44)


def load_yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def validate_with_defaults(cfg: dict) -> dict:
    """What snakemake.utils.validate does: fill defaults, then validate."""
    schema = load_yaml(SCHEMA)
    cfg = copy.deepcopy(cfg)
    base = jsonschema.Draft202012Validator

    def set_defaults(validator, properties, instance, subschema):
        for prop, sub in properties.items():
            if "default" in sub and isinstance(instance, dict):
                instance.setdefault(prop, copy.deepcopy(sub["default"]))
        yield from base.VALIDATORS["properties"](validator, properties, instance, subschema)

    jsonschema.validators.extend(base, {"properties": set_defaults})(schema).validate(cfg)
    return cfg


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A copy of the workflow to run snakemake in."""
    d = tmp_path_factory.mktemp("workflow")
    shutil.copy(ROOT / "Snakefile", d / "Snakefile")
    for sub in ("workflow", "paper_tables", "maps"):
        shutil.copytree(ROOT / sub, d / sub, ignore=shutil.ignore_patterns("__pycache__"))
    for name in MAPS:
        spec = d / "maps" / "radish" / f"{name}.json"
        if not spec.exists():
            spec.parent.mkdir(parents=True, exist_ok=True)
            spec.write_text("{}\n")
    return d


def snakemake(workdir: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, "-m", "snakemake", "--cores", "2", *args], cwd=workdir,
                         capture_output=True, text=True, timeout=240)
    if check:
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def job_counts(output: str) -> dict[str, int]:
    """Jobs per rule of a dry run, without the figure rules (plot_*, workflow/rules/figures.smk)."""
    stats = output.split("Job stats:")[1]
    counts = {}
    for line in stats.splitlines()[3:]:
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if not m:
            break
        counts[m[1]] = int(m[2])
    assert counts.pop("total") == sum(counts.values())
    return {rule: n for rule, n in counts.items() if not rule.startswith("plot_")}


# ---------------------------------------------------------------------------------------------------
# Configs

@pytest.mark.parametrize("name", ["paper", "smoke", "quick"])
def test_configs_are_complete_and_valid(name):
    raw = load_yaml(CONFIGS / f"{name}.yaml")
    assert raw["run"] == name  # results/{run}/ is named after the config
    filled = validate_with_defaults(raw)
    assert filled == raw, "every config spells out every key (a --configfile replaces paper.yaml)"
    assert set(filled["table1"]["domains"]) == {"grid10_d", "grid10_s", "maze9_s", "dynmaze_v1", "dynmaze_v2"}
    assert filled["tables"] == ["table1", "table2", "table3"]
    assert filled["eval"]["seed"] not in filled["seeds"]


def test_schema_defaults_are_the_papers_settings():
    cfg = validate_with_defaults({"run": "x"})
    paper = load_yaml(CONFIGS / "paper.yaml")
    assert {k: v for k, v in cfg.items() if k != "run"} == {k: v for k, v in paper.items() if k != "run"}
    assert cfg["table1"]["envs"] * cfg["per_env"] == 10000
    assert [e * cfg["per_env"] for e in cfg["table2"]["envs"]] == [2000, 10000, 50000]
    assert cfg["eval"]["envs"] * cfg["eval"]["per_env"] == 500
    assert cfg["train"]["snapshot_epoch"] == {"qmdpnet": 100, "transnet": 50}
    assert cfg["train"]["snapshot_epoch_by_domain"]["dynmaze_v2"]["qmdpnet"] == 250
    assert cfg["table3"]["scenarios"] == 25 and cfg["table3"]["models"] == {"d": "grid10_d", "s": "grid10_s"}


@pytest.mark.parametrize("bad", [{"device": "tpu"}, {"seeds": []}, {"table1": {"domains": ["grid99"]}},
                                 {"unknown_key": 1}, {"train": {"snapshot_epoch": {"qmdpnet": 100}}}])
def test_schema_rejects_bad_configs(bad):
    with pytest.raises(jsonschema.ValidationError):
        validate_with_defaults({"run": "x", **bad})


def test_profiles_parse():
    default = load_yaml(ROOT / "workflow" / "profiles" / "default" / "config.yaml")
    slurm = load_yaml(ROOT / "workflow" / "profiles" / "slurm" / "config.yaml")
    assert default["cores"] == "all"
    assert slurm["executor"] == "slurm" and "train_policy" in slurm["set-resources"]


# ---------------------------------------------------------------------------------------------------
# DAGs

@pytest.mark.slow
def test_paper_dag_job_counts_and_paths(workdir):
    res = snakemake(workdir, "-n", "-p")
    assert job_counts(res.stdout) == PAPER_JOBS
    out = res.stdout
    # V1 has its own training run on the Maze 9x9 S data; Table 2's 10,000 reuses Table 1's run
    assert "--data results/paper/data/maze9_s/train_n10000_s0.npz --model transnet --out-dir results/paper/models/dynmaze_v1/transnet/n10000/s0" in out
    # ... with a seed of its own (seed + 100): with the Maze run's seed it would repeat that run bit for bit
    assert "--out-dir results/paper/models/dynmaze_v1/transnet/n10000/s1 --seed 101 " in out
    assert "--out-dir results/paper/models/maze9_s/transnet/n10000/s1 --seed 1 " in out
    assert out.count("--out-dir results/paper/models/grid10_s/transnet/n10000/s0 ") == 1
    # the similar-training-time snapshots (V2 QMDP-Net at 250)
    assert "models/dynmaze_v2/qmdpnet/n10000/s0/snapshots/epoch_0250.pt" in out
    assert "models/grid10_d/transnet/n10000/s0/snapshots/epoch_0050.pt" in out
    # Table 3 on the authors' maps (table3.map_source: authors): D maps with the Grid D models, S maps with the
    # Grid S models, 25 scenarios
    assert "eval/hospital_d/grid10_d/qmdpnet/n10000/s0/best/summary.csv" in out
    assert "eval/fr079_authors_s/grid10_s/transnet/n10000/s0/best/summary.csv" in out
    assert ("--domain map_s --envs 1 --per-env 25 --split eval --seed 1000 "
            "--map results/paper/maps/intel_lab_authors/grid.npz") in out
    assert "--spec maps/radish/fr079_authors.json" in out and "maps/radish/fr079.json" not in out
    assert "table=table3,domain=intel_lab_authors_d,agent=transnet" in out
    assert "--domain grid10_d --envs 100 --per-env 5 --split eval --seed 1000" in out
    assert "results/paper/logs/train/grid10_d/qmdpnet/n10000/s0.log" in out
    assert "results/smoke" not in out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["smoke", "quick"])
def test_reduced_dags(workdir, name):
    res = snakemake(workdir, "-n", "-p", "--configfile", f"workflow/configs/{name}.yaml")
    # same experiments, smaller; smoke runs Table 3 on both map sources
    assert job_counts(res.stdout) == (BOTH_JOBS if name == "smoke" else ONE_SEED_JOBS)
    assert f"results/{name}/tables/comparison.md" in res.stdout
    assert "results/paper/" not in res.stdout  # a --configfile replaces the paper config


def variant_config(workdir: Path, name: str, **changes) -> str:
    """smoke.yaml with some top-level keys replaced, written into the copy (returns its path there)."""
    cfg = load_yaml(CONFIGS / "smoke.yaml")
    cfg.update(changes, run=name)
    path = workdir / "workflow" / "configs" / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path.relative_to(workdir))


@pytest.mark.slow
def test_several_seeds_multiply_the_runs(workdir):
    res = snakemake(workdir, "-n", "--configfile", variant_config(workdir, "seeds3", seeds=[0, 1, 2]))
    counts = job_counts(res.stdout)
    assert counts["train_policy"] == 3 * ONE_SEED_JOBS["train_policy"]  # table2.seeds null: all tables
    assert counts["generate_dataset"] == 3 * ONE_SEED_JOBS["generate_dataset"]
    assert counts["generate_scenarios"] == BOTH_JOBS["generate_scenarios"]  # one evaluation set for all seeds
    assert counts["evaluate_expert"] == BOTH_JOBS["evaluate_expert"]


@pytest.mark.slow
def test_map_source_selects_table3s_grids(workdir):
    """table3.map_source: lidar -> our ingestions (+ the Hospital's only map); both -> every row named by its map."""
    t3 = load_yaml(CONFIGS / "smoke.yaml")["table3"]
    lidar = snakemake(workdir, "-n", "-p", "--configfile",
                      variant_config(workdir, "lidar", table3=dict(t3, map_source="lidar"))).stdout
    assert job_counts(lidar) == ONE_SEED_JOBS
    for name in ("intel_lab", "fr079", "hospital"):
        assert f"--spec maps/radish/{name}.json" in lidar
    assert "_authors" not in lidar
    both = snakemake(workdir, "-n", "-p", "--configfile", "workflow/configs/smoke.yaml").stdout
    for name in ("intel_lab", "intel_lab_authors", "fr079", "fr079_authors", "hospital"):
        assert f"--spec maps/radish/{name}.json" in both
        assert f"table=table3,domain={name}_s,agent=qmdpnet" in both
    assert "hospital_authors" not in both


@pytest.mark.slow
def test_ready_evaluations_are_those_of_finished_runs(workdir, tmp_path):
    """Rule ready_evaluations (workflow/chunk.sh's steps 3 and 5): the experts' evaluations and those of the runs
    whose sessions.csv ends "finished"; a paused run or one in progress (both have best.pt and log.csv) adds none,
    and no training job is planned."""
    d = tmp_path / "wf"
    shutil.copytree(workdir, d, ignore=shutil.ignore_patterns(".snakemake", "results"))
    old = time.time() - 3600
    header = "started,commit,cpu,threads,device,torch,epoch_start,epoch_end,wall_seconds,status\n"
    for seed, statuses in ((0, ["paused", "finished"]), (1, ["finished", "paused"]), (2, ["paused", "running"])):
        data = d / f"results/paper/data/grid10_d/train_n10000_s{seed}.npz"
        data.parent.mkdir(parents=True, exist_ok=True)
        data.write_bytes(b"")
        os.utime(data, (old, old))  # older than the run: the mtime rule reruns no training
        run = d / f"results/paper/models/grid10_d/qmdpnet/n10000/s{seed}"
        (run / "snapshots").mkdir(parents=True)
        for name in ("best.pt", "log.csv"):
            (run / name).write_bytes(b"")
        (run / "sessions.csv").write_text(header + "".join(
            f"2026-12-17T00:00:0{i}Z,abc,cpu,1,cpu,2.13.0,0,{i},1.0,{st}\n" for i, st in enumerate(statuses)))
    res = snakemake(d, "-n", "-p", "ready_evaluations", "--rerun-triggers", "mtime")
    counts = job_counts(res.stdout)
    # grid10_d QMDP-Net seed 0: Table 1 converged + snapshot, Table 3 on the three D maps; the five experts
    assert counts["evaluate_policy"] == 5 and counts["evaluate_expert"] == 5
    assert "train_policy" not in counts and "generate_dataset" not in counts
    assert "eval/grid10_d/grid10_d/qmdpnet/n10000/s0/best/summary.csv" in res.stdout
    assert "eval/hospital_d/grid10_d/qmdpnet/n10000/s0/best/summary.csv" in res.stdout
    assert "qmdpnet/n10000/s1/" not in res.stdout and "qmdpnet/n10000/s2/" not in res.stdout


@pytest.mark.slow
def test_bad_snapshot_epoch_is_a_one_line_config_error(workdir):
    train = dict(load_yaml(CONFIGS / "smoke.yaml")["train"], snapshot_epoch={"qmdpnet": 3, "transnet": 1})
    res = snakemake(workdir, "-n", "--configfile", variant_config(workdir, "badsnap", train=train), check=False)
    assert res.returncode != 0
    assert "config train.snapshot_epoch for grid10_d/qmdpnet = 3" in res.stdout + res.stderr


@pytest.mark.slow
def test_lint_is_clean(workdir):
    res = snakemake(workdir, "--lint", check=False)
    text = res.stdout + res.stderr
    assert "Lints for" not in text, text[-3000:]
    assert res.returncode == 0 and "Congratulations, your workflow is in a good condition!" in text
