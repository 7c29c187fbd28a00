# scripts/train_offline.py: stage I -> cluster ids -> stage II on a collected buffer, one checkpoint.
# Schema (types, unknown keys = error): caps_rl/train/offline.py::TrainOfflineConfig.
#   python scripts/train_offline.py data=data/train_mix sampler=caps steps=2000 output=runs/caps
defaults:
  - train_offline_schema
  - sampler: caps           # configs/sampler/: caps caps_no_agents caps_no_agents_map uniform endpoint anchor per
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

data: ???                 # dataset directory from scripts/collect.py (read only)
episodes: null            # train on its first n episodes (a prefix: the data-scale ladder); null = all
output: ???               # run directory: checkpoint.pt, stats.json, config.yaml
steps: 200                # stage II steps
seed: 0
device: cpu
threads: 0                # torch threads (0 = torch default)
overwrite: false
progress: true

stage1:                   # stage I (caps* samplers only): fit, then label the whole buffer
  steps: 200
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.0
  grad_clip: 1.0
  relabel_batch_size: 256
stage2:                   # stage II (its steps: `steps` above)
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.0
  grad_clip: 1.0

model:                    # sizes shared by the stage I model and the planner (caps_rl.models)
  encoder:
    d_model: 128
    n_heads: 4
    n_layers: 3
  quantizer: vq            # vq | fsq (finite scalar quantisation: see configs/continual_train.yaml)
  vq:
    n_codes: ${sampler.num_clusters}   # overridden to sampler.num_clusters in any case
  fsq:
    levels: [4, 4, 4]                  # quantizer=fsq: prod(levels) must equal sampler.num_clusters

hydra:
  run:
    dir: .
  output_subdir: null
