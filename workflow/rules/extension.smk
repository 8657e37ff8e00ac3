# Beyond the paper (config key `extension`, tables: [extension]; docs/models.md "transnet_learned"):
# TransNet with a learned state classifier against QMDP-Net and TransNet, every (domain, size) of the config.
#   tables/extension_results.csv, tables/extension.tex               Table 1's columns, one row group per (domain, size)
#   figures/extension/{domain}/n{ntraj}/s{seed}/classes.png|pdf       learned class map next to c(s), a few maps
#   figures/extension/{domain}/n{ntraj}/s{seed}/contingency.csv|md    learned class vs c(s), mutual information
# Training and evaluation are train_policy / evaluate_policy / evaluate_expert; the scenario sets are Table 1's.

EXT = config["extension"]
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


EXTENSION_TABLE = f"{RESULTS}/tables/extension.tex"
EXTENSION_TARGETS = []
if "extension" in TABLES:
    EXTENSION_TARGETS = [EXTENSION_TABLE] + [
        f"{EXT_FIGURES}/{domain}/n{ntraj}/s{seed}/{name}"
        for domain, ntraj, seed in extension_runs()
        for name in ("classes.png", "classes.pdf", "contingency.csv", "contingency.md")
    ] if "transnet_learned" in EXT["models"] else [EXTENSION_TABLE]


localrules:
    aggregate_extension,
    render_extension,
    pending_extension,


rule aggregate_extension:
    input:
        lambda wc: sorted({f for _, files in extension_entries() for f in files}),
    output:
        f"{RESULTS}/tables/extension_results.csv",
    params:
        entries=lambda wc: " ".join(f"--entry {e}" for e, _ in extension_entries()),
        epochs=config["compare"]["epochs"],
    log:
        f"{LOGS}/tables/aggregate_extension.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet aggregate --out {output} --epochs {params.epochs} {params.entries} > {log} 2>&1"


rule render_extension:
    input:
        tidy=f"{RESULTS}/tables/extension_results.csv",
        template=repo_path("workflow", "templates", "extension.tex.j2"),
    output:
        EXTENSION_TABLE,
    params:
        out_dir=lambda wc, output: os.path.dirname(output[0]),
        templates_dir=lambda wc, input: os.path.dirname(input.template),
        run=lambda wc: RUN,
    log:
        f"{LOGS}/tables/render_extension.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet render-tables --tables extension --tidy {input.tidy} --out-dir {params.out_dir}"
        " --templates {params.templates_dir} --run {params.run} > {log} 2>&1"


# The extension table from the jobs finished so far, every other cell `pending` (as pending_tables; `store save`
# commits it as paper_tables/{run}/).
rule pending_extension:
    input:
        template=repo_path("workflow", "templates", "extension.tex.j2"),
    output:
        tidy=f"{RESULTS}/pending/extension_results.csv",
        table=f"{RESULTS}/pending/extension.tex",
    params:
        entries=lambda wc: " ".join(f"--entry {e}" for e, _ in extension_entries()),
        epochs=config["compare"]["epochs"],
        out_dir=lambda wc, output: os.path.dirname(output.tidy),
        templates_dir=lambda wc, input: os.path.dirname(input.template),
        run=lambda wc: RUN,
    log:
        f"{LOGS}/tables/pending_extension.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "(python -m transnet aggregate --allow-pending --out {output.tidy} --epochs {params.epochs} {params.entries}"
        " && python -m transnet render-tables --tables extension --tidy {output.tidy} --out-dir {params.out_dir}"
        " --templates {params.templates_dir} --run {params.run}) > {log} 2>&1"


rule plot_learned_classes:
    input:
        checkpoint=lambda wc: f"{model_dir(wc.domain, 'transnet_learned', wc.ntraj, wc.seed)}/best.pt",
        scenarios=f"{RESULTS}/scenarios/{{domain}}.npz",
    output:
        png=report(
            f"{EXT_FIGURES}/{{domain}}/n{{ntraj}}/s{{seed}}/classes.png",
            caption="../report/learned_classes.rst",
            category="Extension: learned classes",
            subcategory="{domain}",
            labels={"figure": "learned classes vs c(s)", "trajectories": "{ntraj}", "seed": "{seed}"},
        ),
        pdf=f"{EXT_FIGURES}/{{domain}}/n{{ntraj}}/s{{seed}}/classes.pdf",
        csv=f"{EXT_FIGURES}/{{domain}}/n{{ntraj}}/s{{seed}}/contingency.csv",
        md=f"{EXT_FIGURES}/{{domain}}/n{{ntraj}}/s{{seed}}/contingency.md",
    params:
        maps=EXT["figure_maps"],
        title=lambda wc: f"{DOMAIN_TITLES.get(wc.domain, wc.domain)}, {int(wc.ntraj):,} trajectories, seed {wc.seed}",
    log:
        f"{LOGS}/figures/extension/{{domain}}/n{{ntraj}}/s{{seed}}.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet figures learned-classes --checkpoint {input.checkpoint} --scenarios {input.scenarios}"
        " --maps {params.maps} --title '{params.title}' --out {output.png} --pdf {output.pdf}"
        " --contingency {output.csv} --contingency-md {output.md} > {log} 2>&1"
