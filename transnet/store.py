"""``python -m transnet store save|restore``: the small state of a run that is committed between chunks.

A run too long for one sitting (the paper config) runs in time-boxed chunks (docs/workflow.md, "Chunked
runs"). After a chunk ``save`` copies what a later chunk needs from ``results/RUN/`` into
``paper_tables/RUN/state/``; on a fresh clone ``restore`` copies it back. Per job:

* a finished training run (``resume/state.pt`` says finished, ``best.pt`` and ``log.csv`` exist):
  ``config.json``, ``log.csv``, ``best.pt``, the table snapshots ``snapshots/epoch_NNNN.pt`` (the
  config's ``train.snapshot_epoch`` values) and ``sessions.csv``;
* an unfinished one (a resume state that is not finished): ``config.json``, ``resume/state.pt``, the
  table snapshots kept under ``resume/snapshots/`` and ``sessions.csv``; ``train`` continues from it;
* a finished evaluation (``summary.csv`` and ``episodes.csv`` exist): both, ``episodes.csv`` only when it
  is at most ``--max-bytes`` (else the evaluation reruns after a restore, with the same result).

Datasets, scenario sets and maps are not stored: they regenerate with the same bytes. ``save`` also copies
the tables rendered from the finished jobs (``results/RUN/pending/``, rule ``pending_tables``; the extension's
``pending_extension`` also leaves its finished figures in ``pending/figures/``) into ``paper_tables/RUN/``. ``state/manifest.csv`` lists every stored file with its size and sha256.

``save`` merges: jobs that are not in ``results/RUN`` stay stored, and a stored job is never replaced by
a local one that is less far (finished beats unfinished, more epochs beat fewer). ``restore`` checks every
file against the manifest first, then copies each job whose directory does not exist locally, and gives
every file and directory it created one modification time, so that Snakemake's mtime rule sees restored
outputs as up to date with each other (the datasets they came from are regenerated *before* the restore:
``workflow/chunk.sh``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from transnet.errors import TransnetError
from transnet.io import atomic_path, atomic_write_text

MIB = 1 << 20
MANIFEST = "manifest.csv"
TABLE_FILES = ("table1_main.tex", "table2_set_size.tex", "table3_realistic.tex", "comparison.md", "comparison.csv",
               "results.csv", "extension.tex", "extension_results.csv")
PENDING_DIRS = ("figures",)  # copied as a tree when pending/ has them (the extension's figures)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=["save", "restore"])
    parser.add_argument("--run", required=True, help="the config's run name (results/RUN, paper_tables/RUN)")
    parser.add_argument("--results", metavar="DIR", help="the run's results (default results/RUN)")
    parser.add_argument("--store", metavar="DIR", help="the committed state (default paper_tables/RUN)")
    parser.add_argument("--configfile", metavar="YAML",
                        help="save: the run's config, for its snapshot epochs (default workflow/configs/RUN.yaml)")
    parser.add_argument("--max-bytes", type=int, default=MIB,
                        help="save: largest file stored (default 1 MiB); a larger required file is an error")


def run(args: argparse.Namespace) -> int:
    results = Path(args.results or f"results/{args.run}")
    store = Path(args.store or f"paper_tables/{args.run}")
    if args.action == "save":
        epochs = snapshot_epochs(Path(args.configfile or f"workflow/configs/{args.run}.yaml"))
        print(save(results, store, epochs, args.max_bytes))
    else:
        print(restore(store, results))
    return 0


# --- what a job is --------------------------------------------------------------------------------

def snapshot_epochs(configfile: Path) -> set[int]:
    """Every snapshot epoch a table of this config evaluates (``train.snapshot_epoch`` and the per-domain ones)."""
    import yaml

    try:
        cfg = yaml.safe_load(configfile.read_text())
        train = cfg.get("train", {}) if isinstance(cfg, dict) else {}
    except FileNotFoundError:
        raise TransnetError(f"{configfile}: config not found (--configfile)") from None
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise TransnetError(f"{configfile}: not a readable YAML config ({type(exc).__name__})") from None
    defaults = {"qmdpnet": 100, "transnet": 50}  # workflow/schemas/config.schema.yaml
    by_model = [train.get("snapshot_epoch") or defaults] + list((train.get("snapshot_epoch_by_domain") or {}).values())
    try:
        return {int(e) for m in by_model for e in m.values()}
    except (AttributeError, TypeError, ValueError):
        raise TransnetError(f"{configfile}: train.snapshot_epoch must map models to epochs") from None


@dataclass
class Job:
    """One stored unit: a training run directory or an evaluation directory (paths relative to results/RUN)."""

    kind: str  # "train" | "eval"
    dir: str
    status: str  # "finished" | "unfinished"
    epochs: int = 0  # training: epochs completed
    files: list[str] = field(default_factory=list)


def _snapshot_names(epochs: set[int]) -> list[str]:
    return [f"epoch_{e:04d}.pt" for e in sorted(epochs)]


def _train_state(path: Path) -> tuple[bool, int] | None:
    """(finished, epochs completed) of a resume state, None if there is none."""
    if not path.is_file():
        return None
    from transnet.training.checkpoint import load_torch  # torch only when there is a state

    state = load_torch(path)
    try:
        return bool(state["finished"]), int(state["epoch"])
    except (KeyError, TypeError, ValueError):
        raise TransnetError(f"{path}: not a training resume state") from None


def train_job(root: Path, rel: str, epochs: set[int]) -> Job | None:
    d = root / rel
    state = _train_state(d / "resume" / "state.pt")
    if state is None or not (d / "config.json").is_file():
        return None  # never completed an epoch: nothing worth keeping
    finished, epoch = state
    extra = ["sessions.csv"] if (d / "sessions.csv").is_file() else []
    if finished and (d / "best.pt").is_file() and (d / "log.csv").is_file():
        snaps = [f"snapshots/{n}" for n in _snapshot_names(epochs) if (d / "snapshots" / n).is_file()]
        return Job("train", rel, "finished", epoch, ["config.json", "log.csv", "best.pt", *snaps, *extra])
    if not finished and (d / "resume" / "state.pt").is_file():
        snaps = [f"resume/snapshots/{n}" for n in _snapshot_names(epochs) if (d / "resume" / "snapshots" / n).is_file()]
        return Job("train", rel, "unfinished", epoch, ["config.json", "resume/state.pt", *snaps, *extra])
    # finished, but Snakemake removed the outputs: `train` rebuilds them from the state
    snaps = [f"resume/snapshots/{n}" for n in _snapshot_names(epochs) if (d / "resume" / "snapshots" / n).is_file()]
    return Job("train", rel, "unfinished", epoch, ["config.json", "resume/state.pt", *snaps, *extra])


def local_jobs(results: Path, epochs: set[int], max_bytes: int) -> tuple[list[Job], list[str]]:
    jobs, notes = [], []
    for d in sorted(results.glob("models/*/*/n*/s*")):
        job = train_job(results, d.relative_to(results).as_posix(), epochs)
        if job:
            jobs.append(job)
    for summary in sorted(results.glob("eval/**/summary.csv")):
        d = summary.parent
        if not (d / "episodes.csv").is_file():
            continue  # not finished (Snakemake writes both)
        rel = d.relative_to(results).as_posix()
        files = ["summary.csv"]
        if (d / "episodes.csv").stat().st_size <= max_bytes:
            files.append("episodes.csv")
        else:
            notes.append(f"{rel}/episodes.csv over {max_bytes} bytes: not stored (the evaluation reruns after a restore)")
        jobs.append(Job("eval", rel, "finished", 0, files))
    return jobs, notes


def _further(new: Job, old: Job) -> bool:
    """Whether ``new`` is at least as far as the stored ``old``."""
    if new.kind == "eval" or old.status == "unfinished" and new.status == "finished":
        return True
    if old.status == "finished" and new.status == "unfinished":
        return False
    return new.epochs >= old.epochs


# --- manifest ---------------------------------------------------------------------------------------

def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


MANIFEST_COLUMNS = ("job", "kind", "status", "epochs", "file", "bytes", "sha256")


def read_manifest(state: Path) -> dict[str, list[dict]]:
    """job dir -> its manifest rows."""
    path = state / MANIFEST
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
    except FileNotFoundError:
        raise TransnetError(f"{path}: not found; expected a store written by `store save`") from None
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        raise TransnetError(f"{path}: not a readable manifest ({exc})") from None
    if rows and set(rows[0]) != set(MANIFEST_COLUMNS):
        raise TransnetError(f"{path}: columns {list(rows[0])}; expected {list(MANIFEST_COLUMNS)}")
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["job"], []).append(r)
    return out


def _stored_job(rows: list[dict]) -> Job:
    r = rows[0]
    try:
        return Job(r["kind"], r["job"], r["status"], int(r["epochs"]), [x["file"] for x in rows])
    except ValueError:
        raise TransnetError(f"manifest: job {r['job']}: epochs must be an integer, got {r['epochs']!r}") from None


def write_manifest(state: Path, jobs: dict[str, Job]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(MANIFEST_COLUMNS)
    for rel in sorted(jobs):
        job = jobs[rel]
        for f in job.files:
            p = state / rel / f
            w.writerow([rel, job.kind, job.status, job.epochs, f, p.stat().st_size, sha256(p)])
    atomic_write_text(state / MANIFEST, buf.getvalue())


# --- save / restore ---------------------------------------------------------------------------------

def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst, suffix=dst.suffix) as tmp:
        shutil.copyfile(src, tmp)


def save(results: Path, store: Path, epochs: set[int], max_bytes: int = MIB) -> str:
    if not results.is_dir():
        raise TransnetError(f"{results}: not found; nothing to save")
    state = store / "state"
    stored = {rel: _stored_job(rows) for rel, rows in read_manifest(state).items()} if (state / MANIFEST).is_file() else {}
    jobs, notes = local_jobs(results, epochs, max_bytes)
    too_big = [f"{j.dir}/{f}" for j in jobs for f in j.files if (results / j.dir / f).stat().st_size > max_bytes]
    if too_big:
        raise TransnetError(f"{results / too_big[0]}: over --max-bytes {max_bytes}; not saved "
                            f"({len(too_big)} such files; nothing was written)")
    kept = updated = 0
    for job in jobs:
        old = stored.get(job.dir)
        if old is not None and not _further(job, old):
            kept += 1
            notes.append(f"{job.dir}: stored {old.status} run ({old.epochs} epochs) is further than the local one; kept")
            continue
        dst = state / job.dir
        for f in job.files:
            src, target = results / job.dir / f, dst / f
            if not target.is_file() or target.stat().st_size != src.stat().st_size or sha256(target) != sha256(src):
                _copy(src, target)
        wanted = {dst / f for f in job.files}
        for p in sorted(dst.rglob("*"), reverse=True):  # files of the job's earlier state (e.g. resume/ once finished)
            if p.is_file() and p not in wanted:
                p.unlink()
            elif p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        stored[job.dir] = job
        updated += 1
    state.mkdir(parents=True, exist_ok=True)
    write_manifest(state, stored)
    tables = [n for n in TABLE_FILES if (results / "pending" / n).is_file()]
    for n in tables:
        _copy(results / "pending" / n, store / n)
    for d in PENDING_DIRS:
        for src in sorted(p for p in (results / "pending" / d).rglob("*") if p.is_file()):
            if src.stat().st_size > max_bytes:
                notes.append(f"{src}: over --max-bytes {max_bytes}; not copied")
                continue
            _copy(src, store / src.relative_to(results / "pending"))
            tables.append(str(src.relative_to(results / "pending")))
    if not tables:
        notes.append(f"{results / 'pending'}: no tables rendered (snakemake pending_tables); tables not updated")
    train = [j for j in stored.values() if j.kind == "train"]
    done = sum(j.status == "finished" for j in train)
    lines = [f"store save: {store}: {done} finished and {len(train) - done} unfinished training runs, "
             f"{sum(j.kind == 'eval' for j in stored.values())} evaluations ({updated} updated, {kept} kept); "
             f"{len(tables)} table files"]
    return "\n".join(lines + [f"  note: {n}" for n in notes])


def restore(store: Path, results: Path) -> str:
    state = store / "state"
    if not (state / MANIFEST).is_file():
        if state.exists():
            raise TransnetError(f"{state / MANIFEST}: not found; expected a store written by `store save`")
        return f"store restore: {store}: nothing stored yet"
    manifest = read_manifest(state)
    for rel, rows in manifest.items():  # everything checked before anything is copied
        for r in rows:
            p = state / rel / r["file"]
            if not p.is_file():
                raise TransnetError(f"{p}: listed in {state / MANIFEST} but missing")
            if str(p.stat().st_size) != r["bytes"] or sha256(p) != r["sha256"]:
                raise TransnetError(f"{p}: size or sha256 differs from {state / MANIFEST} "
                                    "(damaged, or a Git LFS pointer?)")
    created: list[Path] = []
    restored = skipped = 0
    for rel, rows in sorted(manifest.items()):
        dst = results / rel
        if dst.exists():
            skipped += 1  # a local job directory wins: it is this machine's own (newer) work
            continue
        for parent in reversed([dst, *dst.parents]):
            if not parent.exists():
                parent.mkdir()
                created.append(parent)
        for r in rows:
            target = dst / r["file"]
            for parent in reversed(list(target.parents)):
                if not parent.exists():
                    parent.mkdir()
                    created.append(parent)
            _copy(state / rel / r["file"], target)
            created.append(target)
        restored += 1
    stamp = time.time()
    for p in sorted(created, key=lambda p: len(p.parts), reverse=True):  # files first, then their folders
        os.utime(p, (stamp, stamp))
    jobs = [_stored_job(rows) for _, rows in sorted(manifest.items())]
    train = [j for j in jobs if j.kind == "train"]
    done = sum(j.status == "finished" for j in train)
    return (f"store restore: {results}: {restored} jobs restored, {skipped} kept (already here); stored: "
            f"{done} finished and {len(train) - done} unfinished training runs, "
            f"{sum(j.kind == 'eval' for j in jobs)} evaluations")
