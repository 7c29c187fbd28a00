# @package _global_
# The learning curve that sizes offline_384's stage II (scripts/benchmark.py
# preset=offline_384_curve samplers=[uniform,caps] final_suites=[val]): offline_384's cell trained
# to 12,800 stage II steps, its planner saved after 800, 1,600, 3,200 and 6,400 steps and every
# one evaluated on all of val (docs/results_offline_384_curve.md).
defaults:
  - offline_384
  - _self_
stage2:
  steps: 12800
offline:
  snapshots: [800, 1600, 3200, 6400]
