#!/usr/bin/env python3
"""Try the slurm profile on a live cluster: the smoke DAG through sbatch, its tables against a local run's.

    sudo workflow/profiles/slurm/local-cluster.sh      # a one-node cluster on this machine (or use your site's)
    python workflow/profiles/slurm/try_smoke.py [--work DIR] [--local DIR] [--radish DIR]

From the repository root it runs

    snakemake --profile workflow/profiles/slurm --configfile workflow/configs/smoke.yaml \
        --directory DIR/slurm --config radish_dir=RADISH
    snakemake -j2 --configfile workflow/configs/smoke.yaml --directory DIR/local --config radish_dir=RADISH

(the second unless --local names a finished local smoke run; --check DIR checks a finished SLURM run in
DIR/slurm with its log DIR/slurm.log instead of running one) and checks that

* ``results.csv`` and the three ``.tex`` tables of the two runs are byte-identical but for the wall-clock
  seconds (Table 1's "Time (s)" column, the ``snap_time`` rows: the training time of the snapshot, which no
  two runs share, two local runs neither; masked as in tests/test_chunked_smoke.py), and every evaluation's
  ``episodes.csv`` (every step of every scenario) is byte-identical;
* every job of the DAG that has a command went through sbatch: the jobs ``sacct`` lists with working
  directory DIR/slurm, counted per rule (the plugin's ``--comment rule_<rule>...``), equal the DAG's job
  counts (Snakemake's "Job stats", less the target rule ``all``, which runs nothing), all COMPLETED.

It prints both wall times and, per rule, what sbatch received (sacct: partition, CPUs, memory, time limit).
Exit status 0 when every check holds, 1 when one fails, 2 when there is no cluster to try (sbatch does not
answer, or the executor plugin is not installed). tests/test_slurm_smoke.py runs the same checks.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from transnet.tables.render import mask_wall_clock

ROOT = Path(__file__).resolve().parents[3]
SMOKE = ROOT / "workflow" / "configs" / "smoke.yaml"
PROFILE = ROOT / "workflow" / "profiles" / "slurm"
TABLES = ["results.csv", "table1_main.tex", "table2_set_size.tex", "table3_realistic.tex"]
NO_COMMAND = {"all"}  # target rules without a command: Snakemake never submits them
SACCT_FIELDS = ["JobIDRaw", "JobName", "Comment", "State", "ExitCode", "Partition", "AllocCPUS", "ReqMem",
                "Timelimit", "Elapsed", "WorkDir"]


def no_cluster_reason() -> str | None:
    """Why the smoke DAG cannot go through SLURM here (None: sbatch answers and the plugin is installed)."""
    if shutil.which("sbatch") is None:
        return "no sbatch on PATH (no SLURM cluster; workflow/profiles/slurm/local-cluster.sh sets one up)"
    try:
        res = subprocess.run(["sbatch", "--test-only", "--wrap", "true"], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "sbatch --test-only did not answer within 30 s"
    if res.returncode != 0:
        return f"sbatch --test-only fails: {(res.stderr or res.stdout).strip().splitlines()[-1:]}"
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        return "snakemake-executor-plugin-slurm not installed (pip install -r workflow/profiles/slurm/requirements.txt -c environment.txt)"
    return None


def snakemake(args: list[str], log: Path) -> tuple[int, float]:
    """Run snakemake from the repository root with ARGS, output to LOG; (exit status, wall seconds)."""
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"), *args]
    start = time.monotonic()
    with open(log, "w") as out:
        out.write("$ " + " ".join(cmd) + "\n")
        out.flush()
        rc = subprocess.run(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT).returncode
    return rc, time.monotonic() - start


def slurm_smoke_args(workdir: Path, radish: Path, *extra: str) -> list[str]:
    return ["--profile", str(PROFILE.relative_to(ROOT)), "--configfile", str(SMOKE.relative_to(ROOT)),
            "--directory", str(workdir), "--config", f"radish_dir={radish}", *extra]


def local_smoke_args(workdir: Path, radish: Path) -> list[str]:
    return ["-j2", "--configfile", str(SMOKE.relative_to(ROOT)), "--directory", str(workdir),
            "--config", f"radish_dir={radish}", "--show-failed-logs"]


def dag_job_counts(log_text: str) -> collections.Counter:
    """The first "Job stats" table of a snakemake log: rule -> jobs (without the total)."""
    block = log_text.split("Job stats:", 1)[1].split("\n\n", 1)[0]
    counts = collections.Counter()
    for line in block.splitlines():
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if m and m.group(1) != "total":
            counts[m.group(1)] = int(m.group(2))
    return counts


def sacct_jobs(workdir: Path, since: str = "now-1days") -> list[dict]:
    """The jobs sacct knows whose working directory is WORKDIR (allocations only, no steps)."""
    res = subprocess.run(["sacct", "-X", "-n", "-P", "-a", "-S", since, "-E", "now",
                          "--format=" + ",".join(SACCT_FIELDS)], capture_output=True, text=True, check=True)
    rows = [dict(zip(SACCT_FIELDS, line.split("|"))) for line in res.stdout.splitlines() if line]
    return [r for r in rows if Path(r["WorkDir"]).resolve() == workdir.resolve()]


def rule_of(comment: str) -> str:
    """The rule of a plugin job from its --comment: rule_<rule> or rule_<rule>_wildcards_<values>."""
    return comment.removeprefix("rule_").split("_wildcards_", 1)[0]


def resources_by_rule(jobs: list[dict]) -> dict[str, set[tuple[str, ...]]]:
    out = collections.defaultdict(set)
    for j in jobs:
        out[rule_of(j["Comment"])].add((j["Partition"], j["AllocCPUS"], j["ReqMem"], j["Timelimit"]))
    return dict(sorted(out.items()))


def differing_tables(a: Path, b: Path) -> list[str]:
    """The tables (TABLES) missing or different (but for the wall-clock seconds) between the results/smoke/tables of
    A and B."""
    bad = []
    for name in TABLES:
        fa, fb = a / "results" / "smoke" / "tables" / name, b / "results" / "smoke" / "tables" / name
        if not (fa.is_file() and fb.is_file()
                and mask_wall_clock(name, fa.read_text()) == mask_wall_clock(name, fb.read_text())):
            bad.append(name)
    return bad


def wall_clock_cells(a: Path, b: Path) -> int:
    """How many lines of results.csv differ between A and B (all of them snap_time rows when the tables agree)."""
    la, lb = (p.joinpath("results", "smoke", "tables", "results.csv").read_text().splitlines() for p in (a, b))
    return sum(x != y for x, y in zip(la, lb)) + abs(len(la) - len(lb))


def differing_episodes(a: Path, b: Path) -> tuple[int, list[str]]:
    """(number of eval/**/episodes.csv under A, those missing or not byte-identical under B)."""
    ea = sorted(p.relative_to(a) for p in (a / "results" / "smoke" / "eval").glob("**/episodes.csv"))
    bad = [str(r) for r in ea if not ((b / r).is_file() and (a / r).read_bytes() == (b / r).read_bytes())]
    return len(ea), bad


def check_scheduler_saw_every_job(log_text: str, jobs: list[dict]) -> list[str]:
    """Problems (none: every job of the DAG with a command is one COMPLETED sacct job of its rule)."""
    expected = dag_job_counts(log_text)
    for rule in NO_COMMAND:
        expected.pop(rule, None)
    seen = collections.Counter(rule_of(j["Comment"]) for j in jobs)
    problems = []
    if seen != expected:
        problems.append(f"sacct jobs per rule {dict(seen)} != DAG jobs per rule {dict(expected)}")
    not_done = [f"{j['JobIDRaw']} {j['State']}" for j in jobs if j["State"] != "COMPLETED"]
    if not_done:
        problems.append(f"sacct jobs not COMPLETED: {not_done}")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=None, help="working folder (default: a new one under /tmp)")
    parser.add_argument("--local", type=Path, default=None, help="a finished local smoke run to compare with (else one is run)")
    parser.add_argument("--radish", type=Path, default=ROOT.parent / "shared" / "radish", help="the Radish map images")
    parser.add_argument("--check", type=Path, default=None, metavar="DIR",
                        help="check the finished SLURM run DIR/slurm (log DIR/slurm.log) instead of running one")
    args = parser.parse_args(argv)
    reason = no_cluster_reason()
    if reason:
        print(f"try_smoke: no cluster to try: {reason}")
        return 2
    if args.check:
        work = args.check.resolve()
    else:
        work = (args.work or Path(subprocess.check_output(["mktemp", "-d", "/tmp/transnet-slurm-smoke.XXXX"], text=True).strip())).resolve()
        work.mkdir(parents=True, exist_ok=True)
    radish = args.radish.resolve()
    if not args.check:
        print(f"try_smoke: working folder {work}; smoke DAG through SLURM (log {work}/slurm.log) ...", flush=True)
        rc, wall_slurm = snakemake(slurm_smoke_args(work / "slurm", radish), work / "slurm.log")
        print(f"try_smoke: SLURM run: exit {rc}, {wall_slurm:.0f} s wall", flush=True)
        if rc != 0:
            print(f"try_smoke: FAILED: the SLURM run exited with {rc} (see {work}/slurm.log)")
            return 1
    local = args.local.resolve() if args.local else work / "local"
    if args.local is None:
        print(f"try_smoke: the same DAG locally, snakemake -j2 (log {work}/local.log) ...", flush=True)
        rc, wall_local = snakemake(local_smoke_args(local, radish), work / "local.log")
        print(f"try_smoke: local run: exit {rc}, {wall_local:.0f} s wall", flush=True)
        if rc != 0:
            print(f"try_smoke: FAILED: the local run exited with {rc} (see {work}/local.log)")
            return 1
    jobs = sacct_jobs(work / "slurm")
    print(f"try_smoke: sacct lists {len(jobs)} jobs with working directory {work}/slurm; what sbatch received per rule:")
    print(f"  {'rule':<24} {'partition':<10} {'CPUs':>4} {'ReqMem':>7} {'Timelimit':>9}  jobs")
    for rule, res in resources_by_rule(jobs).items():
        for part, cpus, mem, limit in sorted(res):
            n = sum(1 for j in jobs if rule_of(j["Comment"]) == rule and (j["Partition"], j["AllocCPUS"], j["ReqMem"], j["Timelimit"]) == (part, cpus, mem, limit))
            print(f"  {rule:<24} {part:<10} {cpus:>4} {mem:>7} {limit:>9}  {n}")
    problems = check_scheduler_saw_every_job((work / "slurm.log").read_text(), jobs)
    bad = differing_tables(work / "slurm", local)
    if bad:
        problems.append(f"not byte-identical (wall-clock seconds masked) to the local run ({local}): {bad}")
    n_episodes, bad_episodes = differing_episodes(work / "slurm", local)
    if bad_episodes or not n_episodes:
        problems.append(f"episodes.csv not byte-identical to the local run's: {bad_episodes or 'none found'}")
    for p in problems:
        print(f"try_smoke: FAILED: {p}")
    if problems:
        return 1
    print(f"try_smoke: OK: {len(jobs)} jobs through sbatch (every job of the DAG but the target 'all'), all COMPLETED; "
          f"{', '.join(TABLES)} byte-identical to the local run but for the {wall_clock_cells(work / 'slurm', local)} "
          f"wall-clock snap_time rows (Time (s)); {n_episodes} episodes.csv byte-identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
