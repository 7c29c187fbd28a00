# @package _global_
# The budget of every cell of the benchmark tables (scripts/benchmark.py preset=bench).
# Sized by the learning curve on val (preset `curve`, 2026-12-17; its first seed is
# results/sizing/val_curve_seed0.json): SR on val is flat within its noise (+-5 points on 110 scenarios) from round 0 on and
# highest after round 3 for both uniform and caps, so 4 rounds of 24 episodes and 400 x 64 stage II
# draws. No periodic evaluation: a val evaluation costs as much CPU as a round of training; the
# grid evaluates each cell's final planner on the final suites. No weight average (stage2.ema_decay
# stays 0): at this budget it lowered val SR and widened the seed spread (val sweep, 2026-12-17).
rounds: 4
progress: false
collect:
  workers: 2
  episodes_per_round: 24
stage1:
  steps: 150
stage2:
  steps: 400
  batch_size: 64
eval:
  every: 0
  workers: 2
  batch: 8
  videos: 0
logger:
  mode: disabled
