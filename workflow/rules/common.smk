# Plumbing shared by every rule: config validation, path patterns, wildcard constraints, target lists.
# Every path of a run lives under results/{run}/ (run = config["run"]), so configs never collide:
#   maps/{map}/grid.npz                                   ingested realistic maps ({building} or {building}_authors)
#   data/{domain}/train_n{ntraj}_s{seed}.npz              expert training sets (ntraj = envs x per_env)
#   scenarios/{scen}.npz                                  evaluation sets: a domain, or {map}_{d|s}
#   models/{domain}/{model}/n{ntraj}/s{seed}/best.pt      trained networks (+ snapshots/, log.csv)
#   eval/{scen}/expert/summary.csv                        Expert rows
#   eval/{scen}/{domain}/{model}/n{ntraj}/s{seed}/{ckpt}/summary.csv   networks (ckpt: best | epoch_NNNN)
#   tables/results.csv, tables/table{1,2,3}_*.tex, tables/comparison.{csv,md,tex}
# logs/ and benchmarks/ under results/{run}/ mirror these paths.

import os
import re
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.logging import logger
from snakemake.utils import validate

validate(config, schema="../schemas/config.schema.yaml")

RUN = config["run"]
RESULTS = f"results/{RUN}"
LOGS = f"results/{RUN}/logs"
BENCH = f"results/{RUN}/benchmarks"
REPO = Path(workflow.basedir)  # the repository root (where the Snakefile is)


def repo_path(*parts):
    """A file of the repository, relative to the working directory (which `--directory` may move)."""
    return os.path.relpath(REPO.joinpath(*parts))


MODELS = ["qmdpnet", "transnet"]  # the paper's two networks
ALL_MODELS = MODELS + ["transnet_learned"]  # and the extension's (a learned state classifier; extension.smk)
DOMAINS = ["grid10_d", "grid10_s", "maze9_s", "dynmaze_v1", "dynmaze_v2"]
VARIANTS = ["d", "s"]
SEEDS = config["seeds"]
PER_ENV = config["per_env"]
TABLES = config["tables"]


def table3_maps(buildings, source, spec_dir):
    """Map specs Table 3 runs on (table3.map_source; docs/maps.md). Per building: {b} = our ingestion of its
    LIDAR rendering, {b}_authors = the authors' cell map. A building without an {b}_authors spec (the
    Hospital, whose only source is the authors' map, hospital.json) runs once on {b} whatever the source."""
    out = []
    for b in buildings:
        has_authors = os.path.exists(repo_path(spec_dir, f"{b}_authors.json"))
        if source in ("lidar", "both") or not has_authors:
            out.append(b)
        if source in ("authors", "both") and has_authors:
            out.append(f"{b}_authors")
    return out


MAPS = table3_maps(config["table3"]["maps"], config["table3"]["map_source"], config["table3"]["spec_dir"])

MAP_TITLES = {  # map -> (building, source of the grid), for figure titles
    "intel_lab": ("Intel Lab", "LIDAR ingestion"),
    "intel_lab_authors": ("Intel Lab", "authors' map"),
    "fr079": ("Building 079", "LIDAR ingestion"),
    "fr079_authors": ("Building 079", "authors' map"),
    "hospital": ("Hospital", "authors' map"),
}


def map_title(name, variant):
    building, source = MAP_TITLES.get(name, (name, None))
    return f"{building} {variant.upper()}" + (f" ({source})" if source else "")


def _check_config():
    """Cross-key checks the JSON schema cannot express; one line naming the key."""
    train = config["train"]
    for domain in DOMAINS:
        for model in ALL_MODELS:
            epoch = snapshot_epoch(domain, model)
            if epoch % train["snapshot_every"] or epoch > train["max_epochs"]:
                raise WorkflowError(
                    f"config train.snapshot_epoch for {domain}/{model} = {epoch}: expected a multiple of "
                    f"train.snapshot_every ({train['snapshot_every']}) and <= train.max_epochs ({train['max_epochs']})"
                )
    if config["eval"]["seed"] in SEEDS:
        raise WorkflowError(f"config eval.seed = {config['eval']['seed']} is also a training seed; evaluation sets need another seed")


def _by_model(table, model):
    """A per-model config value; transnet_learned falls back to transnet's."""
    return table[model] if model in table or model != "transnet_learned" else table["transnet"]


def snapshot_epoch(domain, model):
    by_domain = config["train"]["snapshot_epoch_by_domain"].get(domain, {})
    if model in by_domain or (model == "transnet_learned" and "transnet" in by_domain):
        return _by_model(by_domain, model)
    return _by_model(config["train"]["snapshot_epoch"], model)



_check_config()

# `python -m transnet` must work from any working directory (snakemake --directory), installed or not.
os.environ.update(PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))


def _export_chunk_controls():
    """--config deadline= / stop_after_epochs= reach the jobs as environment variables (transnet/deadline.py),
    not as parameters, so that a chunk's deadline never makes Snakemake rerun a finished job."""
    if config.get("deadline") is None and config.get("stop_after_epochs") is None:
        return
    import sys
    import time

    sys.path.insert(0, str(REPO))  # this checkout's package, installed or not
    from transnet.deadline import DEADLINE_ENV, STOP_AFTER_ENV, parse_deadline
    from transnet.errors import TransnetError

    if config.get("deadline") is not None:
        try:
            when = parse_deadline(config["deadline"], what="config deadline")
        except TransnetError as exc:
            raise WorkflowError(str(exc)) from None
        os.environ[DEADLINE_ENV] = repr(when)
        logger.info(f"chunk deadline {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(when))} ({DEADLINE_ENV}={when!r})")
    if config.get("stop_after_epochs") is not None:
        os.environ[STOP_AFTER_ENV] = str(config["stop_after_epochs"])


_export_chunk_controls()


wildcard_constraints:
    domain="|".join(DOMAINS),
    model="|".join(ALL_MODELS),
    ntraj=r"\d+",
    seed=r"\d+",
    ckpt=r"best|epoch_\d{4}",
    map="|".join(MAPS),
    variant="d|s",
    scen="|".join(DOMAINS + [f"{m}_{v}" for m in MAPS for v in VARIANTS]),


# ---------------------------------------------------------------------------------------------------
# Which data and model feed which cell

def ntraj_of(envs):
    return envs * PER_ENV


def table2_seeds():
    """Seeds of Table 2's runs: table2.seeds, or the global seeds when it is null."""
    return config["table2"]["seeds"] if config["table2"]["seeds"] is not None else SEEDS


def train_runs():
    """(domain, ntraj, seed) of every network run the configured tables evaluate (each for both models)."""
    n_main = ntraj_of(config["table1"]["envs"])
    runs = set()
    if "table1" in TABLES:
        runs |= {(model_domain(d), n_main, s) for d in config["table1"]["domains"] for s in SEEDS}
    if "table2" in TABLES:
        runs |= {(config["table2"]["domain"], ntraj_of(e), s) for e in config["table2"]["envs"] for s in table2_seeds()}
    if "table3" in TABLES:
        runs |= {(config["table3"]["models"][v], n_main, s) for v in VARIANTS for s in SEEDS}
    return sorted(runs)


def train_data_domain(domain):
    """Domain whose expert dataset trains `domain`'s networks: V1 learns from the static maze (SPEC §3)."""
    return "maze9_s" if domain == "dynmaze_v1" else domain


V1_SEED_OFFSET = 100  # V1's own training runs: initialisation and batch order seed = table seed + this


def train_seed(domain, seed):
    """The ``train --seed`` of `domain`'s run for table seed `seed`. V1 trains on the Maze 9x9 S dataset of the
    same seed (SPEC Q3: a new run on the Maze data); with the Maze run's own seed it would be that run again,
    bit for bit (the same config.json), so its initialisation and batch order get a seed of their own."""
    return int(seed) + V1_SEED_OFFSET if domain == "dynmaze_v1" else int(seed)


def model_domain(domain):
    """Domain whose trained networks are evaluated on `domain` (V1 may reuse the maze models, SPEC Q3)."""
    if domain == "dynmaze_v1" and config["data"]["v1_training"] == "maze_model":
        return "maze9_s"
    return domain


def ckpt_name(epoch):
    return f"epoch_{epoch:04d}"


def model_dir(domain, model, ntraj, seed):
    return f"{RESULTS}/models/{domain}/{model}/n{ntraj}/s{seed}"


def network_eval(scen, domain, model, ntraj, seed, ckpt):
    return f"{RESULTS}/eval/{scen}/{domain}/{model}/n{ntraj}/s{seed}/{ckpt}/summary.csv"


def expert_eval(scen):
    return f"{RESULTS}/eval/{scen}/expert/summary.csv"


def checkpoint_input(wildcards):
    """best.pt, or the snapshots/ folder of the run when a snapshot is evaluated."""
    d = model_dir(wildcards.domain, wildcards.model, wildcards.ntraj, wildcards.seed)
    return f"{d}/best.pt" if wildcards.ckpt == "best" else f"{d}/snapshots"


def checkpoint_path(wildcards, input):
    if wildcards.ckpt == "best":
        return input.checkpoint
    return f"{input.checkpoint}/{wildcards.ckpt}.pt"


def scenario_domain_args(wildcards):
    """`generate` arguments of an evaluation set: a Table 1 domain, or a map with its D/S variant."""
    if wildcards.scen in DOMAINS:
        return f"--domain {wildcards.scen} --envs {config['eval']['envs']} --per-env {config['eval']['per_env']}"
    name, variant = wildcards.scen.rsplit("_", 1)
    return f"--domain map_{variant} --envs 1 --per-env {config['table3']['scenarios']}"


def scenario_inputs(wildcards):
    if wildcards.scen in DOMAINS:
        return {}
    name, _ = wildcards.scen.rsplit("_", 1)
    return {"grid": f"{RESULTS}/maps/{name}/grid.npz"}


def map_arg(wildcards, input):
    return f"--map {input.grid}" if "grid" in input.keys() else ""


def eval_k_arg(wildcards):
    k = config["table3"]["k"]
    return f"--k {k}" if (k is not None and wildcards.scen not in DOMAINS) else ""


def eval_repeats(wildcards):
    key = "repeats" if wildcards.ckpt == "best" else "snapshot_repeats"
    return config["eval"][key]


def flag(enabled, name):
    return name if enabled else ""


def gpu_count():
    return 1 if config["device"] == "cuda" else 0


# ---------------------------------------------------------------------------------------------------
# Aggregation entries: (table, row, agent, group, seed) -> summary (+ training log)

def _entry(table, row, agent, group, seed, summary, log=None):
    text = f"table={table},domain={row},agent={agent},group={group},seed={seed},summary={summary}"
    return text + (f",log={log}" if log else "")


def aggregate_entries():
    """Every (entry string, files it reads) of the tables this config regenerates."""
    out = []
    n_main = ntraj_of(config["table1"]["envs"])
    if "table1" in TABLES:
        for d in config["table1"]["domains"]:
            out.append((_entry("table1", d, "expert", "converged", 0, expert_eval(d)), [expert_eval(d)]))
            md = model_domain(d)
            for model in MODELS:
                for seed in SEEDS:
                    log = f"{model_dir(md, model, n_main, seed)}/log.csv"
                    best = network_eval(d, md, model, n_main, seed, "best")
                    snap = network_eval(d, md, model, n_main, seed, ckpt_name(snapshot_epoch(d, model)))
                    out.append((_entry("table1", d, model, "converged", seed, best, log), [best, log]))
                    out.append((_entry("table1", d, model, "snapshot", seed, snap), [snap]))
    if "table2" in TABLES:
        d = config["table2"]["domain"]
        for envs in config["table2"]["envs"]:
            n = ntraj_of(envs)
            for model in MODELS:
                for seed in table2_seeds():
                    best = network_eval(d, d, model, n, seed, "best")
                    out.append((_entry("table2", f"{d}_n{n}", model, "converged", seed, best), [best]))
    if "table3" in TABLES:
        for m in MAPS:
            for v in VARIANTS:
                md = config["table3"]["models"][v]
                for model in MODELS:
                    for seed in SEEDS:
                        best = network_eval(f"{m}_{v}", md, model, n_main, seed, "best")
                        out.append((_entry("table3", f"{m}_{v}", model, "converged", seed, best), [best]))
    return out


TABLE_OUTPUTS = {
    "table1": f"{RESULTS}/tables/table1_main.tex",
    "table2": f"{RESULTS}/tables/table2_set_size.tex",
    "table3": f"{RESULTS}/tables/table3_realistic.tex",
    "comparison_csv": f"{RESULTS}/tables/comparison.csv",
    "comparison_md": f"{RESULTS}/tables/comparison.md",
    "comparison_tex": f"{RESULTS}/tables/comparison.tex",
}


def scenario_sets():
    """Every evaluation set the configured tables use."""
    scens = []
    if "table1" in TABLES:
        scens += config["table1"]["domains"]
    if "table2" in TABLES:
        scens.append(config["table2"]["domain"])
    if "table3" in TABLES:
        scens += [f"{m}_{v}" for m in MAPS for v in VARIANTS]
    return sorted(set(scens))


def input_targets():
    """What `snakemake inputs` builds: every dataset and scenario set (and, through them, map) of this config.
    They are not committed (docs/workflow.md, "Chunked runs"): a fresh clone regenerates them, same bytes."""
    runs = train_runs() + extension_runs()
    datasets = {f"{RESULTS}/data/{train_data_domain(d)}/train_n{n}_s{s}.npz" for d, n, s in runs}
    scens = sorted(set(scenario_sets()) | set(extension_domains()))
    return sorted(datasets) + [f"{RESULTS}/scenarios/{scen}.npz" for scen in scens]


PAPER_TABLES = [t for t in TABLES if t != "extension"]


def all_targets():
    """What `snakemake all` builds: the three tables and the comparison when the config has any of the paper's
    tables, the extension's table and figure when it has "extension" (extension.smk), and FIGURE_TARGETS."""
    out = list(TABLE_OUTPUTS.values()) if PAPER_TABLES else []
    return out + list(globals().get("EXTENSION_TARGETS", [])) + list(globals().get("FIGURE_TARGETS", []))


# ---------------------------------------------------------------------------------------------------
# The extension (beyond the paper; extension.smk): every (domain, envs) of config extension, each model

if "extension" in TABLES and "extension" not in config:
    raise WorkflowError("config tables lists extension but the config has no extension section "
                        "(see workflow/configs/extension.yaml)")
EXT = config.get("extension", {})

def extension_domains():
    return list(EXT["domains"]) if "extension" in TABLES else []


def extension_runs():
    """(domain, ntraj, seed) of every extension training run (each for every model of extension.models)."""
    if "extension" not in TABLES:
        return []
    return sorted({(d, ntraj_of(e), s) for d in EXT["domains"] for e in EXT["envs"] for s in SEEDS})


EXT_FIGURES = f"{RESULTS}/figures/extension"


def extension_row(domain, ntraj):
    return f"{domain}_n{ntraj}"


def extension_entries():
    """(entry string, files it reads) of the extension table: an Expert row per domain, every model converged
    (best.pt + its log) and at its snapshot epoch."""
    out = []
    for domain, ntraj, seed in extension_runs():
        row = extension_row(domain, ntraj)
        if seed == SEEDS[0]:
            out.append((_entry("extension", row, "expert", "converged", 0, expert_eval(domain)), [expert_eval(domain)]))
        for model in EXT["models"]:
            log = f"{model_dir(domain, model, ntraj, seed)}/log.csv"
            best = network_eval(domain, domain, model, ntraj, seed, "best")
            snap = network_eval(domain, domain, model, ntraj, seed, ckpt_name(snapshot_epoch(domain, model)))
            out.append((_entry("extension", row, model, "converged", seed, best, log), [best, log]))
            out.append((_entry("extension", row, model, "snapshot", seed, snap), [snap]))
    return out


def learned_args(wc):
    """train flags of extension.learned (the classifier of transnet_learned)."""
    names = {"learned_classes": "--learned-classes", "classifier_kernel": "--classifier-kernel",
             "classifier_hidden": "--classifier-hidden", "class_assignment": "--class-assignment"}
    return " ".join(f"{flag} {EXT['learned'][key]}" for key, flag in names.items() if key in EXT["learned"])


# ---------------------------------------------------------------------------------------------------
# Evaluations whose checkpoint is final (workflow/chunk.sh, rule ready_evaluations)

_NETWORK_EVAL = re.compile(
    rf"{re.escape(RESULTS)}/eval/[^/]+/(?P<domain>[^/]+)/(?P<model>[^/]+)/n(?P<ntraj>\d+)/s(?P<seed>\d+)/[^/]+/summary\.csv"
)


def training_finished(run_dir):
    """Whether the training run in run_dir is complete: best.pt and log.csv exist and the last call in its
    sessions.csv (docs/training.md) ended "finished". A run that stopped at a deadline ends "paused", and a run
    in progress "running", although both have a best.pt and a log.csv of the epochs so far."""
    from transnet.training.sessions import last_status

    d = Path(run_dir)
    return (d / "best.pt").is_file() and (d / "log.csv").is_file() and last_status(d / "sessions.csv") == "finished"


def ready_evaluation_targets():
    """Every evaluation the tables read whose checkpoint is final already: the experts', and those of finished
    training runs. workflow/chunk.sh builds them before and after its deadline-bound step: inside that step two
    training jobs keep both cores busy, and the evaluations of a run that finished (seconds each) would wait
    behind the next training job, possibly until the deadline, leaving their table cells pending."""
    entries = (aggregate_entries() if PAPER_TABLES else []) + extension_entries()
    out = []
    for f in sorted({f for _, files in entries for f in files if f.startswith(f"{RESULTS}/eval/")}):
        m = _NETWORK_EVAL.fullmatch(f)
        if m is None or training_finished(model_dir(**m.groupdict())):  # no match: an expert's evaluation
            out.append(f)
    return out
