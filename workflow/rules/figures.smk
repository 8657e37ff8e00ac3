# Figures for every trained run of this config (python -m transnet figures ...; docs/figures.md):
#   figures/kernels/{domain}/n{ntraj}/s{seed}/{which}.png|pdf    'move south' kernels, QMDP-Net and TransNet
#   figures/kernels/{domain}/n{ntraj}/s{seed}/{which}_sheet.png  TransNet: every class x action
#   figures/curves/{domain}/n{ntraj}/s{seed}.png|pdf             loss and lr of both networks, overlaid
#   figures/dynmaze/dynmaze_v2.png|pdf                           a V2 maze in both gate states, expert's path
#   figures/maps/{map}_{variant}/s{seed}.png                     map, scenarios, each agent's trajectory
# Only runs the tables already need are drawn, so figures never trigger extra training.
# Every figure is flagged for `snakemake --report` with a caption from workflow/report/.

FIGURES = f"{RESULTS}/figures"
KERNEL_SETS = ["planner", "filter"]

report: "../report/workflow.rst"

DOMAIN_TITLES = {
    "grid10_d": "Grid 10x10 D",
    "grid10_s": "Grid 10x10 S",
    "maze9_s": "Maze 9x9 S",
    "dynmaze_v1": "Dynamic Maze V1 9x9 S",
    "dynmaze_v2": "Dynamic Maze V2 9x9 S",
}


# (domain, ntraj) of every network run the configured tables evaluate
_N_MAIN = ntraj_of(config["table1"]["envs"])
_FIGURE_RUNS = train_runs()

FIGURE_TARGETS = [
    f"{FIGURES}/kernels/{domain}/n{ntraj}/s{seed}/{which}{ext}"
    for domain, ntraj, seed in _FIGURE_RUNS
    for which in KERNEL_SETS
    for ext in (".png", ".pdf", "_sheet.png")
] + [
    f"{FIGURES}/curves/{domain}/n{ntraj}/s{seed}{ext}"
    for domain, ntraj, seed in _FIGURE_RUNS
    for ext in (".png", ".pdf")
]
if "table1" in TABLES and "dynmaze_v2" in config["table1"]["domains"]:
    FIGURE_TARGETS += [f"{FIGURES}/dynmaze/dynmaze_v2{ext}" for ext in (".png", ".pdf")]
if "table3" in TABLES:
    FIGURE_TARGETS += [f"{FIGURES}/maps/{m}_{v}/s{seed}.png" for m in MAPS for v in VARIANTS for seed in SEEDS]


rule plot_kernels:
    input:
        qmdpnet=lambda wc: f"{model_dir(wc.domain, 'qmdpnet', wc.ntraj, wc.seed)}/best.pt",
        transnet=lambda wc: f"{model_dir(wc.domain, 'transnet', wc.ntraj, wc.seed)}/best.pt",
    output:
        png=report(
            f"{FIGURES}/kernels/{{domain}}/n{{ntraj}}/s{{seed}}/{{which}}.png",
            caption="../report/kernels.rst",
            category="Learned kernels",
            subcategory="{domain}",
            labels={"figure": "{which}, move south", "trajectories": "{ntraj}", "seed": "{seed}"},
        ),
        pdf=f"{FIGURES}/kernels/{{domain}}/n{{ntraj}}/s{{seed}}/{{which}}.pdf",
        sheet=report(
            f"{FIGURES}/kernels/{{domain}}/n{{ntraj}}/s{{seed}}/{{which}}_sheet.png",
            caption="../report/kernel_sheet.rst",
            category="Learned kernels",
            subcategory="{domain}",
            labels={"figure": "{which}, all classes", "trajectories": "{ntraj}", "seed": "{seed}"},
        ),
    wildcard_constraints:
        which="|".join(KERNEL_SETS),
    log:
        f"{LOGS}/figures/kernels/{{domain}}/n{{ntraj}}/s{{seed}}/{{which}}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet figures kernels --checkpoint {input.qmdpnet} --checkpoint {input.transnet}"
        " --which {wildcards.which} --action 1 --out {output.png} --pdf --sheet {output.sheet} > {log} 2>&1"


rule plot_curves:
    input:
        qmdpnet_log=lambda wc: f"{model_dir(wc.domain, 'qmdpnet', wc.ntraj, wc.seed)}/log.csv",
        transnet_log=lambda wc: f"{model_dir(wc.domain, 'transnet', wc.ntraj, wc.seed)}/log.csv",
        qmdpnet_snapshots=lambda wc: f"{model_dir(wc.domain, 'qmdpnet', wc.ntraj, wc.seed)}/snapshots",
        transnet_snapshots=lambda wc: f"{model_dir(wc.domain, 'transnet', wc.ntraj, wc.seed)}/snapshots",
    output:
        png=report(
            f"{FIGURES}/curves/{{domain}}/n{{ntraj}}/s{{seed}}.png",
            caption="../report/curves.rst",
            category="Learning curves",
            subcategory="{domain}",
            labels={"trajectories": "{ntraj}", "seed": "{seed}"},
        ),
        pdf=f"{FIGURES}/curves/{{domain}}/n{{ntraj}}/s{{seed}}.pdf",
    params:
        qmdpnet=lambda wc, input: os.path.dirname(input.qmdpnet_log),
        transnet=lambda wc, input: os.path.dirname(input.transnet_log),
        title=lambda wc: f"{DOMAIN_TITLES[wc.domain]}, {wc.ntraj} trajectories, seed {wc.seed}",
    log:
        f"{LOGS}/figures/curves/{{domain}}/n{{ntraj}}/s{{seed}}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet figures curves --run qmdpnet={params.qmdpnet} --run transnet={params.transnet}"
        " --title '{params.title}' --out {output.png} --pdf > {log} 2>&1"


rule plot_dynmaze:
    input:
        scenarios=f"{RESULTS}/scenarios/dynmaze_v2.npz",
    output:
        png=report(
            f"{FIGURES}/dynmaze/dynmaze_v2.png",
            caption="../report/dynmaze.rst",
            category="Dynamic maze",
        ),
        pdf=f"{FIGURES}/dynmaze/dynmaze_v2.pdf",
    log:
        f"{LOGS}/figures/dynmaze/dynmaze_v2.log",
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["evaluate"],
        runtime=config["runtime_min"]["evaluate"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet figures dynmaze --scenarios {input.scenarios} --out {output.png} --pdf > {log} 2>&1"


rule plot_map_trajectories:
    input:
        qmdpnet=lambda wc: f"{model_dir(config['table3']['models'][wc.variant], 'qmdpnet', _N_MAIN, wc.seed)}/best.pt",
        transnet=lambda wc: f"{model_dir(config['table3']['models'][wc.variant], 'transnet', _N_MAIN, wc.seed)}/best.pt",
        scenarios=f"{RESULTS}/scenarios/{{map}}_{{variant}}.npz",
        grid=f"{RESULTS}/maps/{{map}}/grid.npz",
    output:
        report(
            f"{FIGURES}/maps/{{map}}_{{variant}}/s{{seed}}.png",
            caption="../report/maps.rst",
            category="Realistic maps",
            subcategory="{map}",
            labels={"variant": "{variant}", "seed": "{seed}"},
        ),
    params:
        k=lambda wc: f"--k {config['table3']['k']}" if config["table3"]["k"] is not None else "",
        exact_expert=flag(config["data"]["exact_expert"], "--exact-expert"),
        device=config["device"],
        title=lambda wc: (
            f"{map_title(wc.map, wc.variant)}: converged "
            f"{DOMAIN_TITLES[config['table3']['models'][wc.variant]]} networks and the expert, seed {wc.seed}"
        ),
    log:
        f"{LOGS}/figures/maps/{{map}}_{{variant}}/s{{seed}}.log",
    benchmark:
        f"{BENCH}/figures/maps/{{map}}_{{variant}}/s{{seed}}.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["evaluate"],
        runtime=config["runtime_min"]["evaluate"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet figures maps --scenarios {input.scenarios} --grid {input.grid}"
        " --agent qmdpnet={input.qmdpnet} --agent transnet={input.transnet} --expert {params.exact_expert}"
        " --count 3 {params.k} --device {params.device} --threads {threads} --title {params.title:q}"
        " --out {output} > {log} 2>&1"
