# Every stage and every table on tiny sizes: a wiring test of the whole DAG (<= 5 min on 2 cores).
# The numbers mean nothing. Outputs: results/smoke/.
run: smoke
radish_dir: ../shared/radish  # development/CI copy of the maps (the default is maps/radish/cache)
device: cpu
seeds: [0]
per_env: 2
tables: [table1, table2, table3]

table1:
  domains: [grid10_d, grid10_s, maze9_s, dynmaze_v1, dynmaze_v2]
  envs: 20

table2:
  domain: grid10_s
  envs: [10, 20, 40]
  seeds: null

table3:
  maps: [intel_lab, fr079, hospital]
  map_source: both   # both sources: wires every map spec through the DAG
  spec_dir: maps/radish
  scenarios: 2
  models: {d: grid10_d, s: grid10_s}
  k: 10

data:
  exact_expert: false
  v1_training: maze_data

train:
  max_epochs: 2
  snapshot_every: 1
  snapshot_epoch: {qmdpnet: 2, transnet: 1}
  snapshot_epoch_by_domain:
    dynmaze_v2: {qmdpnet: 2, transnet: 1}
  batch_size: 10           # an epoch needs >= batch_size blocks of 4 steps
  curriculum: {qmdpnet: [100], transnet: [100]}   # one stage (SPEC Q4 default; decision and evidence: docs/training.md "Training recipe")
  exact_belief: false

eval:
  envs: 5
  per_env: 2
  seed: 1000
  repeats: 1
  snapshot_repeats: 1

compare:
  epochs: total
  tol_sr: 5.0
  tol_tl: 0.15
  tol_cr: 5.0

runtime_min:
  ingest_map: 5
  generate_dataset: 5
  generate_scenarios: 5
  train_policy: 5
  evaluate: 5
mem_mb:
  ingest_map: 1000
  generate_dataset: 1000
  generate_scenarios: 1000
  train_policy: 2000
  evaluate: 2000
