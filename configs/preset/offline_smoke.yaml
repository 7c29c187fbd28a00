# @package _global_
# The offline cell machinery end to end in seconds (tests/experiments/test_offline_grid.py): a tiny
# model on a tiny dataset (the test builds it and passes its path as offline.dataset).
progress: false
sampler:
  num_clusters: 8
model:
  encoder: {d_model: 16, n_heads: 2, n_layers: 1, subgraph_layers: 1, dim_feedforward: 32}
  decoder: {hidden: 16, target_hidden: 16, n_top_targets: 4}
  vq: {restart_buffer: 512, n_codes: 8, init_batches: 1}
stage1: {steps: 3, batch_size: 8}
stage2: {steps: 4, batch_size: 8}
eval:
  every: 0
  workers: 0
  videos: 0
logger:
  mode: disabled
offline:
  dataset: offline_smoke
  build: scripts/collect.py suite=train_mix episodes=4 seed=0 max_episode_s=3 output=data/offline_smoke
