# The paper's experiments (Tables 1-3), at the paper's sizes. Outputs: results/paper/.
# Every key is spelled out; workflow/schemas/config.schema.yaml documents each one.
run: paper
radish_dir: maps/radish/cache  # git-ignored; missing images are downloaded from the pinned addresses in maps/radish/*.json and sha256-checked
device: auto          # "cuda" also requests a GPU for train_policy (slurm profile)
seeds: [0, 1, 2]      # the paper reports one run per network; one seed swings a Grid D cell by up to 20 points (docs/training.md), so Tables 1 and 3 report mean +- 95% CI over 3
per_env: 5            # successful expert trajectories per environment
tables: [table1, table2, table3]

table1:               # 2,000 envs x 5 = 10,000 trajectories per domain
  domains: [grid10_d, grid10_s, maze9_s, dynmaze_v1, dynmaze_v2]
  envs: 2000

table2:               # Grid 10x10 S with 2,000 / 10,000 / 50,000 trajectories; 2,000 envs reuses Table 1
  domain: grid10_s
  envs: [400, 2000, 10000]
  seeds: [0]           # Table 2 on one seed (50,000-trajectory runs cost 5x per epoch); null = the global seeds

table3:               # converged Grid D / Grid S models on the realistic maps, 25 trials each
  maps: [intel_lab, fr079, hospital]
  map_source: authors   # the authors' cell maps, as the paper (lidar | authors | both; docs/maps.md)
  spec_dir: maps/radish
  scenarios: 25
  models: {d: grid10_d, s: grid10_s}
  k: null             # 3 max(H, W)

data:
  exact_expert: false
  v1_training: maze_data   # V1: own run on the Maze 9x9 S dataset

train:
  max_epochs: 2000
  snapshot_every: 50
  snapshot_epoch: {qmdpnet: 100, transnet: 50}            # "similar training time"
  snapshot_epoch_by_domain:
    dynmaze_v2: {qmdpnet: 250, transnet: 50}
  batch_size: 100          # BPTT streams (QN)
  curriculum: {qmdpnet: [100], transnet: [100]}   # one stage, as QN's train.py, LCI and the paper's Time column (docs/training.md, "Training recipe")
  exact_belief: false

eval:                 # 100 fresh envs x 5 = 500 scenarios per domain, from another seed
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

runtime_min:          # per job; the paper's runs took up to ~3 h per 250 epochs on one CPU
  ingest_map: 10
  generate_dataset: 360
  generate_scenarios: 30
  train_policy: 2880
  evaluate: 120
mem_mb:
  ingest_map: 2000
  generate_dataset: 8000
  generate_scenarios: 2000
  train_policy: 8000
  evaluate: 4000
