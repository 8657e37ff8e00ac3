# Beyond the paper (config key `extension`, tables: [extension]; docs/models.md "transnet_learned"):
# TransNet with a learned state classifier against QMDP-Net and TransNet, every (domain, size) of the config.
#   tables/extension_results.csv, tables/extension.tex               Table 1's columns, one row group per (domain, size)
#   figures/extension/{domain}/n{ntraj}/s{seed}/classes.png|pdf       learned class map next to c(s), a few maps
#   figures/extension/{domain}/n{ntraj}/s{seed}/contingency.csv|md    learned class vs c(s), mutual information
# QMDP-Net and TransNet train with train_policy, transnet_learned with train_learned_policy (its classifier settings,
# extension.learned, are its parameters, so changing them retrains it alone); evaluation is evaluate_policy /
# evaluate_expert on Table 1's scenario sets.

EXTENSION_TABLE = f"{RESULTS}/tables/extension.tex"
EXTENSION_TARGETS = []
if "extension" in TABLES:
    EXTENSION_TARGETS = [EXTENSION_TABLE] + [
        f"{EXT_FIGURES}/{domain}/n{ntraj}/s{seed}/{name}"
        for domain, ntraj, seed in extension_runs()
        for name in ("classes.png", "classes.pdf", "contingency.csv", "contingency.md")
    ] if "transnet_learned" in EXT["models"] else [EXTENSION_TABLE]


ruleorder: train_learned_policy > train_policy


rule train_learned_policy:
    input:
        data=lambda wc: f"{RESULTS}/data/{train_data_domain(wc.domain)}/train_n{wc.ntraj}_s{wc.seed}.npz",
    output:
        best=f"{RESULTS}/models/{{domain}}/transnet_learned/n{{ntraj}}/s{{seed}}/best.pt",
        log=f"{RESULTS}/models/{{domain}}/transnet_learned/n{{ntraj}}/s{{seed}}/log.csv",
        snapshots=directory(f"{RESULTS}/models/{{domain}}/transnet_learned/n{{ntraj}}/s{{seed}}/snapshots"),
    params:
        seed=lambda wc: train_seed(wc.domain, wc.seed),
        out_dir=lambda wc, output: os.path.dirname(output.best),
        max_epochs=config["train"]["max_epochs"],
        snapshot_every=config["train"]["snapshot_every"],
        batch_size=config["train"]["batch_size"],
        device=config["device"],
        exact_belief=flag(config["train"]["exact_belief"], "--exact-belief"),
        curriculum=",".join(str(x) for x in _by_model(config["train"]["curriculum"], "transnet_learned")),
        learned=learned_args,
    log:
        f"{LOGS}/train/{{domain}}/transnet_learned/n{{ntraj}}/s{{seed}}.log",
    benchmark:
        f"{BENCH}/train/{{domain}}/transnet_learned/n{{ntraj}}/s{{seed}}.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["train_policy"],
        runtime=config["runtime_min"]["train_policy"],
        gpu=gpu_count(),
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet train --data {input.data} --model transnet_learned --out-dir {params.out_dir}"
        " --seed {params.seed} --threads {threads} --device {params.device}"
        " --max-epochs {params.max_epochs} --snapshot-every {params.snapshot_every} --batch-size {params.batch_size}"
        " --curriculum {params.curriculum} {params.learned}"
        " {params.exact_belief}"
        " > {log} 2>&1"


localrules:
    aggregate_extension,
    render_extension,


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


# The extension table from the jobs finished so far, every other cell `pending` (as pending_tables), and the
# figures and contingency tables finished so far (PNG, CSV, Markdown) under pending/figures/; `store save --run
# extension` commits both under paper_tables/extension/. In a config without the paper's tables (extension.yaml)
# the rule is named pending_tables, so that workflow/chunk.sh runs the extension in chunks as it runs the paper.
rule:
    name:
        "pending_extension" if PAPER_TABLES else "pending_tables"  # what workflow/chunk.sh runs in its step 4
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
        figures=" ".join(f for f in EXTENSION_TARGETS if f.startswith(EXT_FIGURES) and not f.endswith(".pdf")),
        figures_root=f"{RESULTS}/figures",
    log:
        f"{LOGS}/tables/pending_extension.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "(python -m transnet aggregate --allow-pending --out {output.tidy} --epochs {params.epochs} {params.entries}"
        " && python -m transnet render-tables --tables extension --tidy {output.tidy} --out-dir {params.out_dir}"
        " --templates {params.templates_dir} --run {params.run}"
        " && rm -rf {params.out_dir}/figures"
        " && for f in {params.figures}; do if [ -f $f ]; then mkdir -p {params.out_dir}/figures/$(dirname ${{f#{params.figures_root}/}})"
        " && cp $f {params.out_dir}/figures/${{f#{params.figures_root}/}}; fi; done) > {log} 2>&1"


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
        maps=EXT.get("figure_maps", 4),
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
