# Expert training sets (SPEC §3) and evaluation scenario sets (SPEC §3, §6).


rule generate_dataset:
    output:
        f"{RESULTS}/data/{{domain}}/train_n{{ntraj}}_s{{seed}}.npz",
    params:
        envs=lambda wc: int(wc.ntraj) // PER_ENV,
        per_env=PER_ENV,
        exact_expert=flag(config["data"]["exact_expert"], "--exact-expert"),
    log:
        f"{LOGS}/data/{{domain}}/train_n{{ntraj}}_s{{seed}}.log",
    benchmark:
        f"{BENCH}/data/{{domain}}/train_n{{ntraj}}_s{{seed}}.tsv"
    threads: 4
    resources:
        mem_mb=config["mem_mb"]["generate_dataset"],
        runtime=config["runtime_min"]["generate_dataset"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet generate --domain {wildcards.domain} --split train"
        " --envs {params.envs} --per-env {params.per_env} --seed {wildcards.seed}"
        " --workers {threads} {params.exact_expert} --out {output} > {log} 2>&1"


rule generate_scenarios:
    input:
        unpack(scenario_inputs),
    output:
        f"{RESULTS}/scenarios/{{scen}}.npz",
    params:
        domain=scenario_domain_args,
        map=map_arg,
        seed=config["eval"]["seed"],
    log:
        f"{LOGS}/scenarios/{{scen}}.log",
    benchmark:
        f"{BENCH}/scenarios/{{scen}}.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["generate_scenarios"],
        runtime=config["runtime_min"]["generate_scenarios"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet generate {params.domain} --split eval --seed {params.seed}"
        " {params.map} --workers {threads} --out {output} > {log} 2>&1"
