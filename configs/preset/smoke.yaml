# @package _global_
# The grid machinery end to end in seconds (tests/experiments): a few short episodes, a tiny model.
rounds: 2
progress: false
collect:
  workers: 0  # in the cell's process: the grid is under test here, not the workers
  episodes_per_round: 2
  max_episode_s: 6
buffer:
  capacity: 2000
sampler:
  num_clusters: 8
model:
  encoder: {d_model: 16, n_heads: 2, n_layers: 1, subgraph_layers: 1, dim_feedforward: 32}
  decoder: {hidden: 16, target_hidden: 16, n_top_targets: 4}
  vq: {restart_buffer: 512, n_codes: 8}
stage1: {steps: 2, batch_size: 8}
stage2: {steps: 2, batch_size: 8}
eval:
  suite: val
  every: 1
  limit: 2
  workers: 0
  videos: 0
logger:
  mode: disabled
