# The paper's tables: tidy CSV of every reproduced number, LaTeX tables, and the comparison.

# On a cluster every job with a command goes through the scheduler, the two table rules of `all` included
# (seconds each), so that sacct sees the whole DAG; `all` and `inputs` run nothing, and `pending_tables`
# (workflow/chunk.sh's step 4, from the finished jobs only) stays on the submitting machine.
localrules:
    all,
    inputs,
    pending_tables,
    ready_evaluations,


# Every evaluation whose checkpoint is final (ready_evaluation_targets(), common.smk): workflow/chunk.sh runs it
# before and after its deadline-bound step, so that no finished run's table cells wait for a free core.
rule ready_evaluations:
    input:
        lambda wc: ready_evaluation_targets(),


rule aggregate_results:
    input:
        lambda wc: sorted({f for _, files in aggregate_entries() for f in files}),
    output:
        f"{RESULTS}/tables/results.csv",
    params:
        entries=lambda wc: " ".join(f"--entry {e}" for e, _ in aggregate_entries()),
        epochs=config["compare"]["epochs"],
    log:
        f"{LOGS}/tables/aggregate.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet aggregate --out {output} --epochs {params.epochs} {params.entries} > {log} 2>&1"


rule render_tables:
    input:
        tidy=f"{RESULTS}/tables/results.csv",
        reference=[repo_path("paper_tables", "reference", f"{t}.csv") for t in ("table1", "table2", "table3")],
        templates=[
            repo_path("workflow", "templates", name)
            for name in ("table1_main.tex.j2", "table2_set_size.tex.j2", "table3_realistic.tex.j2", "comparison.tex.j2")
        ],
    output:
        **TABLE_OUTPUTS,
    params:
        out_dir=lambda wc, output: os.path.dirname(output.table1),
        reference_dir=lambda wc, input: os.path.dirname(input.reference[0]),
        templates_dir=lambda wc, input: os.path.dirname(input.templates[0]),
        run=lambda wc: RUN,
        tol_sr=config["compare"]["tol_sr"],
        tol_tl=config["compare"]["tol_tl"],
        tol_cr=config["compare"]["tol_cr"],
    log:
        f"{LOGS}/tables/render.log",
    threads: 1
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet render-tables --tidy {input.tidy} --out-dir {params.out_dir}"
        " --reference-dir {params.reference_dir} --templates {params.templates_dir} --run {params.run}"
        " --tol-sr {params.tol_sr} --tol-tl {params.tol_tl} --tol-cr {params.tol_cr} > {log} 2>&1"


# The tables from the jobs finished so far, every other cell `pending` (chunked runs, docs/workflow.md):
# no file inputs, so it runs whatever is missing; `workflow/chunk.sh` forces it after every chunk and
# `store save` commits its output as paper_tables/{run}/.
# (A config without the paper's tables, e.g. extension, gets its pending_tables from extension.smk.)
if PAPER_TABLES:

    rule pending_tables:
        input:
            reference=[repo_path("paper_tables", "reference", f"{t}.csv") for t in ("table1", "table2", "table3")],
            templates=[
                repo_path("workflow", "templates", name)
                for name in ("table1_main.tex.j2", "table2_set_size.tex.j2", "table3_realistic.tex.j2", "comparison.tex.j2")
            ],
        output:
            tidy=f"{RESULTS}/pending/results.csv",
            **{k: f"{RESULTS}/pending/{os.path.basename(v)}" for k, v in TABLE_OUTPUTS.items()},
        params:
            entries=lambda wc: " ".join(f"--entry {e}" for e, _ in aggregate_entries()),
            epochs=config["compare"]["epochs"],
            out_dir=lambda wc, output: os.path.dirname(output.tidy),
            reference_dir=lambda wc, input: os.path.dirname(input.reference[0]),
            templates_dir=lambda wc, input: os.path.dirname(input.templates[0]),
            run=lambda wc: RUN,
            tol_sr=config["compare"]["tol_sr"],
            tol_tl=config["compare"]["tol_tl"],
            tol_cr=config["compare"]["tol_cr"],
        log:
            f"{LOGS}/tables/pending.log",
        threads: 1
        conda:
            "../envs/transnet.yaml"
        shell:
            "(python -m transnet aggregate --allow-pending --out {output.tidy} --epochs {params.epochs} {params.entries}"
            " && python -m transnet render-tables --tidy {output.tidy} --out-dir {params.out_dir}"
            " --reference-dir {params.reference_dir} --templates {params.templates_dir} --run {params.run}"
            " --tol-sr {params.tol_sr} --tol-tl {params.tol_tl} --tol-cr {params.tol_cr}) > {log} 2>&1"
