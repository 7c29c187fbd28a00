# @package _global_
# An offline cell (scripts/benchmark.py preset=offline_6144): stage I once and stage II once on the
# first 6144 episodes of the fixed train_mix dataset of 6,144 expert-driven episodes (the data-scale
# ladder's rungs are its prefixes). Build it once (about 40 min on 2 workers, 17 GB):
#   python scripts/collect.py suite=train_mix episodes=6144 seed=0 save_every=96 workers=2 output=data/train_mix_6144_s0
# The model is the bench preset's (configs/continual_train.yaml). Stage I: three passes over the
# data at batch 32 (the bench cell's 600 x 32 on about 6k samples). Stage II: 200 x 64 = 12.8k
# draws (about 0.03 passes), the plateau of the val learning curve (offline_6144_curve, 3 seeds of
# uniform and caps, results/offline_6144_curve/): uniform plateaus at 6.4k draws and caps at 12.8k,
# both peak at 12.8k and fall after it, and the budget is the larger, as at every smaller rung.
progress: false
stage1:
  steps: 35700
  batch_size: 32
stage2:
  steps: 200
  batch_size: 64
eval:
  every: 0
  workers: 2
  batch: 8
  videos: 0
logger:
  mode: disabled
offline:
  dataset: train_mix_6144_s0
  episodes: 6144
  build: python scripts/collect.py suite=train_mix episodes=6144 seed=0 save_every=96 workers=2 output=data/train_mix_6144_s0
