# Beyond the paper (issue #15): TransNet with a learned state classifier (transnet_learned, the paper's own §3.1
# proposal) against QMDP-Net and TransNet, at the quick config's sizes: Grid 10x10 S and Maze 9x9 S trained on
# 1,000 and 5,000 trajectories (200 and 1,000 envs x 5), <= 200 epochs, all evaluated on the same 500 scenarios
# per domain (the quick/Table 1 sets). Outputs: results/extension/tables/extension.tex (Table 1's columns) and
# results/extension/figures/extension/ (learned class maps next to c(s), contingency table, mutual information).
# Not the paper: its numbers have no reference row. Run: snakemake -j1 --configfile workflow/configs/extension.yaml
run: extension
radish_dir: maps/radish/cache
device: auto
seeds: [0]
per_env: 5
tables: [extension]

extension:
  domains: [grid10_s, maze9_s]
  envs: [200, 1000]
  models: [qmdpnet, transnet, transnet_learned]
  figure_maps: 4

data:
  exact_expert: false
  v1_training: maze_data

train:
  max_epochs: 200
  snapshot_every: 50
  snapshot_epoch: {qmdpnet: 100, transnet: 50, transnet_learned: 50}
  snapshot_epoch_by_domain:
    dynmaze_v2: {qmdpnet: 200, transnet: 50}
  batch_size: 100
  curriculum: {qmdpnet: [100], transnet: [100], transnet_learned: [100]}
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
  train_policy: 240
  evaluate: 30
mem_mb:
  ingest_map: 2000
  generate_dataset: 4000
  generate_scenarios: 2000
  train_policy: 4000
  evaluate: 4000
