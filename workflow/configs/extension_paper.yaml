# The extension (extension.yaml) at the paper's Table 1 size: Grid 10x10 S and Maze 9x9 S trained on 10,000
# trajectories (2,000 envs x 5), three seeds, the paper's 2,000-epoch cap and schedule, evaluated on the same 500
# scenarios per domain. To run after the reproduction of record has finished its Table 1 jobs (the two cores are
# its), in chunks like the paper: workflow/chunk.sh workflow/configs/extension_paper.yaml 2h30m, then commit
# paper_tables/extension_paper/ (table, figures and resume state; unfinished cells read "pending").
run: extension_paper
radish_dir: maps/radish/cache
device: auto
seeds: [0, 1, 2]
per_env: 5
tables: [extension]

extension:
  domains: [grid10_s, maze9_s]
  envs: [2000]
  models: [qmdpnet, transnet, transnet_learned]
  figure_maps: 4

data:
  exact_expert: false
  v1_training: maze_data

train:
  max_epochs: 2000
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
  train_policy: 2880
  evaluate: 30
mem_mb:
  ingest_map: 2000
  generate_dataset: 4000
  generate_scenarios: 2000
  train_policy: 4000
  evaluate: 4000
