# Imitation training of QMDP-Net and TransNet (SPEC §5). One run per (domain, model, size, seed);
# Dynamic Maze V1 trains on the Maze 9x9 S dataset (SPEC §3), with a seed of its own (common.train_seed).


rule train_policy:
    input:
        data=lambda wc: f"{RESULTS}/data/{train_data_domain(wc.domain)}/train_n{wc.ntraj}_s{wc.seed}.npz",
    output:
        best=f"{RESULTS}/models/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/best.pt",
        log=f"{RESULTS}/models/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/log.csv",
        snapshots=directory(f"{RESULTS}/models/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/snapshots"),
    params:
        seed=lambda wc: train_seed(wc.domain, wc.seed),
        out_dir=lambda wc, output: os.path.dirname(output.best),
        max_epochs=config["train"]["max_epochs"],
        snapshot_every=config["train"]["snapshot_every"],
        batch_size=config["train"]["batch_size"],
        device=config["device"],
        exact_belief=flag(config["train"]["exact_belief"], "--exact-belief"),
        curriculum=lambda wc: ",".join(str(x) for x in config["train"]["curriculum"][wc.model]),
    log:
        f"{LOGS}/train/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}.log",
    benchmark:
        f"{BENCH}/train/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}.tsv"
    threads: 1  # small ops: one thread per run and runs in parallel beat two threads per run (measured)
    resources:
        mem_mb=config["mem_mb"]["train_policy"],
        runtime=config["runtime_min"]["train_policy"],
        gpu=gpu_count(),
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet train --data {input.data} --model {wildcards.model} --out-dir {params.out_dir}"
        " --seed {params.seed} --threads {threads} --device {params.device}"
        " --max-epochs {params.max_epochs} --snapshot-every {params.snapshot_every} --batch-size {params.batch_size}"
        " --curriculum {params.curriculum}"
        " {params.exact_belief}"
        " > {log} 2>&1"
