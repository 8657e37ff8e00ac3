# Realistic maps (Table 3): a Radish occupancy image -> a grid of cells, per maps/radish/{map}.json.


rule ingest_map:
    input:
        spec=lambda wc: repo_path(config["table3"]["spec_dir"], f"{wc.map}.json"),
    output:
        grid=f"{RESULTS}/maps/{{map}}/grid.npz",
        preview=f"{RESULTS}/maps/{{map}}/preview.png",
    params:
        radish_dir=config["radish_dir"],
    log:
        f"{LOGS}/maps/{{map}}.log",
    benchmark:
        f"{BENCH}/maps/{{map}}.tsv"
    threads: 1
    resources:
        mem_mb=config["mem_mb"]["ingest_map"],
        runtime=config["runtime_min"]["ingest_map"],
    conda:
        "../envs/transnet.yaml"
    shell:
        "python -m transnet ingest-map --spec {input.spec} --radish-dir {params.radish_dir}"
        " --out {output.grid} --preview {output.preview} > {log} 2>&1"
