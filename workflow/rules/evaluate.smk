# Closed-loop evaluation (SPEC §6): every agent and snapshot on the same stored scenario set.


rule evaluate_expert:
    input:
        scenarios=f"{RESULTS}/scenarios/{{scen}}.npz",
    output:
        summary=f"{RESULTS}/eval/{{scen}}/expert/summary.csv",
        episodes=f"{RESULTS}/eval/{{scen}}/expert/episodes.csv",
    params:
        repeats=config["eval"]["repeats"],
        device=config["device"],
        exact_expert=flag(config["data"]["exact_expert"], "--exact-expert"),
    log:
        f"{LOGS}/eval/{{scen}}/expert.log",
    benchmark:
        f"{BENCH}/eval/{{scen}}/expert.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["evaluate"],
        runtime=config["runtime_min"]["evaluate"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet evaluate --scenarios {input.scenarios} --agent expert"
        " --out-episodes {output.episodes} --out-summary {output.summary} --label {wildcards.scen}/expert"
        " --repeats {params.repeats} --threads {threads} {params.exact_expert} > {log} 2>&1"


rule evaluate_policy:
    input:
        scenarios=f"{RESULTS}/scenarios/{{scen}}.npz",
        checkpoint=checkpoint_input,
    output:
        summary=f"{RESULTS}/eval/{{scen}}/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/{{ckpt}}/summary.csv",
        episodes=f"{RESULTS}/eval/{{scen}}/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/{{ckpt}}/episodes.csv",
    params:
        checkpoint=checkpoint_path,
        repeats=eval_repeats,
        k=eval_k_arg,
        device=config["device"],
    log:
        f"{LOGS}/eval/{{scen}}/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/{{ckpt}}.log",
    benchmark:
        f"{BENCH}/eval/{{scen}}/{{domain}}/{{model}}/n{{ntraj}}/s{{seed}}/{{ckpt}}.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["evaluate"],
        runtime=config["runtime_min"]["evaluate"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet evaluate --scenarios {input.scenarios} --agent network --checkpoint {params.checkpoint}"
        " --out-episodes {output.episodes} --out-summary {output.summary}"
        " --label {wildcards.scen}/{wildcards.domain}/{wildcards.model}/n{wildcards.ntraj}/s{wildcards.seed}/{wildcards.ckpt}"
        " --repeats {params.repeats} {params.k} --device {params.device} --threads {threads} > {log} 2>&1"
