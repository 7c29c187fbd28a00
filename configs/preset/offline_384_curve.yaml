# @package _global_
# The learning curve that sizes offline_384's stage II (scripts/benchmark.py
# preset=offline_384_curve samplers=[uniform,caps] final_suites=[val]): offline_384's cell trained
# to 1,600 stage II steps at batch 64 (102k draws, about 4.3 passes over its 23.7k samples), its
# planner saved after 200, 400 and 800 steps and every one evaluated on all of val
# (docs/results_offline_384_curve.md). offline_96's curve plateaus at about 2 passes (12.8k draws
# of 6k samples) and falls after it, so this one brackets 2 passes of the 4x larger rung: 0.5, 1.1,
# 2.2 and 4.3 passes.
defaults:
  - offline_384
  - _self_
stage2:
  steps: 1600
offline:
  snapshots: [200, 400, 800]
