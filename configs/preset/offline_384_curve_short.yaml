# @package _global_
# The left end of offline_384's learning curve (scripts/benchmark.py preset=offline_384_curve_short
# samplers=[uniform,caps] final_suites=[val]): offline_384_curve's first point (12.8k draws) is
# its best for uniform seed 0, so this curve looks below it: the planner after 50 and 100 stage II
# steps and the final one after 200 (the same seeds draw the same batches: its last point is
# offline_384_curve's first, planner for planner).
defaults:
  - offline_384
  - _self_
stage2:
  steps: 200
offline:
  snapshots: [50, 100]
