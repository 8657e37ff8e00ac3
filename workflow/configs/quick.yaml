# All three tables at reduced data and epochs: a first look at the trends in <= 3 h on 2 cores
# (estimate ~1 h: a 200-env training epoch takes ~1 s on one core). Data are 1/10 of the paper's and
# epochs are capped at 200 (the paper converged after 248-1,565), so expect the networks below the
# paper's numbers. Snapshots at the paper's epochs, except V2 QMDP-Net at the cap. Outputs: results/quick/.
run: quick
radish_dir: maps/radish/cache  # git-ignored; missing images are downloaded from the pinned addresses in maps/radish/*.json and sha256-checked
device: auto
seeds: [0]
per_env: 5
tables: [table1, table2, table3]

table1:
  domains: [grid10_d, grid10_s, maze9_s, dynmaze_v1, dynmaze_v2]
  envs: 200

table2:
  domain: grid10_s
  envs: [40, 200, 1000]
  seeds: null

table3:
  maps: [intel_lab, fr079, hospital]
  map_source: authors
  spec_dir: maps/radish
  scenarios: 25
  models: {d: grid10_d, s: grid10_s}
  k: null

data:
  exact_expert: false
  v1_training: maze_data

train:
  max_epochs: 200
  snapshot_every: 50
  snapshot_epoch: {qmdpnet: 100, transnet: 50}
  snapshot_epoch_by_domain:
    dynmaze_v2: {qmdpnet: 200, transnet: 50}
  batch_size: 100          # BPTT streams (QN)
  curriculum: {qmdpnet: [100], transnet: [100]}   # one stage (SPEC Q4 default; decision and evidence: docs/training.md "Training recipe")
  exact_belief: false

eval:
  envs: 100
  per_env: 5
  seed: 1000
  repeats: 1
  snapshot_repeats: 1

compare:
  epochs: total
  tol_sr: 5.0
  tol_tl: 0.15
  tol_cr: 5.0

runtime_min:
  ingest_map: 10
  generate_dataset: 30
  generate_scenarios: 10
  train_policy: 120
  evaluate: 30
mem_mb:
  ingest_map: 2000
  generate_dataset: 4000
  generate_scenarios: 2000
  train_policy: 4000
  evaluate: 4000
