$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  Experiment facts of one reproduction run (workflow/configs/*.yaml). Defaults are the paper's
  settings (SPEC sections 3, 5, 6 and the DECISION defaults of section 8). Cores, threads and cluster
  settings are not here: they belong to workflow/profiles/.
type: object
additionalProperties: false
required: [run]

$defs:
  domain:
    enum: [grid10_d, grid10_s, maze9_s, dynmaze_v1, dynmaze_v2]
  model:
    enum: [qmdpnet, transnet, transnet_learned]
  epochs_by_model:
    description: Per model; transnet_learned (the extension) takes transnet's value when it has none.
    type: object
    additionalProperties: false
    required: [qmdpnet, transnet]
    properties:
      qmdpnet: {type: integer, minimum: 1}
      transnet: {type: integer, minimum: 1}
      transnet_learned: {type: integer, minimum: 1}

  curriculum:
    description: Trajectory-length limits of the training stages, e.g. [4, 100] (QN README's two-stage recipe) or [100] (one stage, nothing truncated).
    type: array
    minItems: 1
    items: {type: integer, minimum: 1}

  curriculum_by_model:
    type: object
    additionalProperties: false
    required: [qmdpnet, transnet]
    properties:
      qmdpnet: {$ref: "#/$defs/curriculum"}
      transnet: {$ref: "#/$defs/curriculum"}
      transnet_learned: {$ref: "#/$defs/curriculum"}

properties:
  run:
    description: Name of this configuration; every output lives under results/{run}/ so configs never collide.
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
  radish_dir:
    description: Folder holding the Radish map images named by the specs in maps/radish/ (relative to the working directory).
    type: string
    default: maps/radish/cache
  device:
    description: Torch device for training and evaluation; "cuda" also makes train_policy request a GPU (resource gpu=1).
    enum: [auto, cpu, cuda]
    default: auto
  seeds:
    description: Independent replications (training data and network initialisation). With more than one seed every cell reports mean +- 95% CI.
    type: array
    items: {type: integer, minimum: 0}
    minItems: 1
    uniqueItems: true
    default: [0, 1, 2]
  per_env:
    description: Successful expert trajectories per training environment (SPEC section 3).
    type: integer
    minimum: 1
    default: 5
  tables:
    description: >
      Which of the paper's tables this run regenerates (the rendered files always hold all three; missing cells
      read "--"), and "extension" for the beyond-the-paper table of the extension section (its own files under
      tables/extension*). An empty list of paper tables renders none of them.
    type: array
    items: {enum: [table1, table2, table3, extension]}
    uniqueItems: true
    default: [table1, table2, table3]

  extension:
    description: >
      Beyond the paper (tables contains "extension"): TransNet with a learned state classifier (transnet_learned,
      the paper's section 3.1 proposal) against QMDP-Net and TransNet, trained on every (domain, envs) pair and
      evaluated on the same scenario sets as Table 1, rendered with Table 1's columns (tables/extension.tex), plus
      the learned class maps and the contingency table of learned class vs the hand-coded c(s) (docs/models.md).
      No default: only configs that run it (workflow/configs/extension.yaml) have the section.
    type: object
    additionalProperties: false
    properties:
      domains:
        type: array
        items: {enum: [grid10_d, grid10_s, maze9_s]}
        uniqueItems: true
        minItems: 1
        default: [grid10_s, maze9_s]
      envs:
        description: Training-set sizes in environments (x per_env trajectories), each trained for every domain and model.
        type: array
        items: {type: integer, minimum: 2}
        uniqueItems: true
        minItems: 1
        default: [200, 1000]
      models:
        type: array
        items: {$ref: "#/$defs/model"}
        uniqueItems: true
        minItems: 1
        default: [qmdpnet, transnet, transnet_learned]
      learned:
        description: "The classifier of transnet_learned (train flags; absent keys take the model's defaults: learned_classes 16, classifier_kernel 3, classifier_hidden 32, class_assignment soft)."
        type: object
        additionalProperties: false
        default: {}
        properties:
          learned_classes: {type: integer, minimum: 1}
          classifier_kernel: {type: integer, minimum: 1}
          classifier_hidden: {type: integer, minimum: 1}
          class_assignment: {enum: [soft, straight_through, gumbel]}
      figure_maps:
        description: Maps of each domain's evaluation set drawn in the class-map figure.
        type: integer
        minimum: 1
        default: 4

  table1:
    type: object
    additionalProperties: false
    default: {}
    properties:
      domains:
        type: array
        items: {$ref: "#/$defs/domain"}
        uniqueItems: true
        minItems: 1
        default: [grid10_d, grid10_s, maze9_s, dynmaze_v1, dynmaze_v2]
      envs:
        description: Training environments per domain (x per_env trajectories).
        type: integer
        minimum: 2
        default: 2000

  table2:
    type: object
    additionalProperties: false
    default: {}
    properties:
      domain:
        $ref: "#/$defs/domain"
        default: grid10_s
      envs:
        description: Training-set sizes in environments (x per_env trajectories). The size equal to table1.envs reuses Table 1's runs.
        type: array
        items: {type: integer, minimum: 2}
        uniqueItems: true
        minItems: 1
        default: [400, 2000, 10000]
      seeds:
        description: "Seeds of Table 2's runs; null = the global seeds. The paper config runs Table 2 on one seed (its 50,000-trajectory runs cost 5x an epoch); the size equal to table1.envs then reports that seed of Table 1's runs."
        type: ["array", "null"]
        items: {type: integer, minimum: 0}
        minItems: 1
        uniqueItems: true
        default: [0]

  table3:
    type: object
    additionalProperties: false
    default: {}
    properties:
      maps:
        description: >
          Buildings (map names). A building's grid from our ingestion of its LIDAR rendering is the spec
          maps/radish/{name}.json, the authors' cell map {name}_authors.json; a building with only one of
          them (the Hospital: hospital.json is the authors' map) uses that one for every map_source.
        type: array
        items: {type: string, pattern: "^[a-z0-9_]+$"}
        uniqueItems: true
        minItems: 1
        default: [intel_lab, fr079, hospital]
      map_source:
        description: >
          Which grids Table 3 runs on: "authors" = the TransNet authors' cell maps, the grids the paper's
          Table 3 used (default, a like-for-like comparison); "lidar" = our ingestion of the LIDAR renderings;
          "both" = each building on both (Table 3 and the comparison name each row's source). docs/maps.md.
        enum: [authors, lidar, both]
        default: authors
      spec_dir:
        description: Folder of the ingest-map specs, relative to the repository root.
        type: string
        default: maps/radish
      scenarios:
        description: Scenarios (trials) per map and variant.
        type: integer
        minimum: 1
        default: 25
      models:
        description: Which converged Table 1 domain's models run on the D and S variants.
        type: object
        additionalProperties: false
        default: {d: grid10_d, s: grid10_s}
        properties:
          d: {$ref: "#/$defs/domain"}
          s: {$ref: "#/$defs/domain"}
      k:
        description: Value-iteration steps on the maps; null = the default 3 max(H, W) (SPEC Q11).
        type: [integer, "null"]
        minimum: 1
        default: null

  data:
    type: object
    additionalProperties: false
    default: {}
    properties:
      exact_expert:
        description: QN's exact QMDP expert instead of the LCI expert (SPEC Q9); used for data and the Expert rows.
        type: boolean
        default: false
      v1_training:
        description: >
          Dynamic Maze V1 networks (SPEC Q3): "maze_data" = own training run on the Maze 9x9 S dataset (default;
          its initialisation and batch order are seeded with seed + 100, else it would repeat the Maze run);
          "maze_model" = reuse the Maze 9x9 S models (the allowed shortcut).
        enum: [maze_data, maze_model]
        default: maze_data

  train:
    type: object
    additionalProperties: false
    default: {}
    properties:
      max_epochs:
        description: Epoch cap (SPEC Q5).
        type: integer
        minimum: 1
        default: 2000
      snapshot_every:
        description: Save the current weights every N epochs (SPEC section 5).
        type: integer
        minimum: 1
        default: 50
      snapshot_epoch:
        description: Table 1 "similar training time" snapshot per model; must be a multiple of snapshot_every and <= max_epochs.
        $ref: "#/$defs/epochs_by_model"
        default: {qmdpnet: 100, transnet: 50}
      snapshot_epoch_by_domain:
        description: "Per-domain overrides of snapshot_epoch (the paper: V2 QMDP-Net at epoch 250)."
        type: object
        propertyNames: {$ref: "#/$defs/domain"}
        additionalProperties: {$ref: "#/$defs/epochs_by_model"}
        default: {dynmaze_v2: {qmdpnet: 250, transnet: 50}}
      curriculum:
        description: "Training stages per model (SPEC Q4; the recipe decision and its evidence: docs/training.md). [100] = one stage; [4, 100] = QN README's curriculum, epochs counted cumulatively. transnet_learned takes transnet's when it has none."
        $ref: "#/$defs/curriculum_by_model"
        default: {qmdpnet: [100], transnet: [100]}
      batch_size:
        description: BPTT streams per batch (QN 100). Tiny configs need fewer, since an epoch needs at least one batch of 4-step blocks.
        type: integer
        minimum: 1
        default: 100
      exact_belief:
        description: TransNet's source-cell belief prediction instead of the paper's destination cell (SPEC Q1).
        type: boolean
        default: false

  eval:
    type: object
    additionalProperties: false
    default: {}
    properties:
      envs:
        description: Fresh evaluation environments per domain.
        type: integer
        minimum: 1
        default: 100
      per_env:
        description: Scenarios per evaluation environment.
        type: integer
        minimum: 1
        default: 5
      seed:
        description: Seed of every evaluation scenario set; must differ from the training seeds.
        type: integer
        minimum: 0
        default: 1000
      repeats:
        description: Rollouts per scenario for converged policies and the expert.
        type: integer
        minimum: 1
        default: 1
      snapshot_repeats:
        description: Rollouts per scenario for the snapshot columns (SPEC Q7; 2 gives the paper's 0.1% granularity).
        type: integer
        minimum: 1
        default: 1

  compare:
    type: object
    additionalProperties: false
    default: {}
    properties:
      epochs:
        description: Table 1 converged "Epochs" = epochs run ("total", SPEC Q6) or the best epoch.
        enum: [total, best]
        default: total
      tol_sr: {description: "SR tolerance, percentage points", type: number, minimum: 0, default: 5.0}
      tol_tl: {description: "TL tolerance, fraction of the paper's TL", type: number, minimum: 0, default: 0.15}
      tol_cr: {description: "CR tolerance, percentage points", type: number, minimum: 0, default: 5.0}

  runtime_min:
    description: Wall-clock estimate per job in minutes (resources.runtime), to be scaled to the config's sizes.
    type: object
    additionalProperties: false
    default: {}
    properties:
      ingest_map: {type: integer, minimum: 1, default: 10}
      generate_dataset: {type: integer, minimum: 1, default: 360}
      generate_scenarios: {type: integer, minimum: 1, default: 30}
      train_policy: {type: integer, minimum: 1, default: 2880}
      evaluate: {type: integer, minimum: 1, default: 120}
  mem_mb:
    description: Memory per job in MB (resources.mem_mb).
    type: object
    additionalProperties: false
    default: {}
    properties:
      ingest_map: {type: integer, minimum: 1, default: 2000}
      generate_dataset: {type: integer, minimum: 1, default: 8000}
      generate_scenarios: {type: integer, minimum: 1, default: 2000}
      train_policy: {type: integer, minimum: 1, default: 8000}
      evaluate: {type: integer, minimum: 1, default: 4000}

  # Chunk controls (docs/workflow.md, "Chunked runs"): given on the command line with --config, never in a
  # config file; no default, and not job parameters (they reach the jobs as environment variables).
  deadline:
    description: >
      End of a time-boxed chunk: a Unix time (date -d '+5 hours' +%s) or a duration from when the workflow
      loads (90m, 5h, 3600s). Training stops before an epoch that would end after it (resume state saved, job
      not done); commands started after it exit at once. Exported to jobs as TRANSNET_DEADLINE.
    type: [number, string]
  stop_after_epochs:
    description: Every training job stops after this many epochs of its call (a deterministic interruption for tests). Exported as TRANSNET_STOP_AFTER_EPOCHS.
    type: integer
    minimum: 1
