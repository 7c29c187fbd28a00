# @package _global_
# The learning curve that sizes offline_96's stage II (scripts/benchmark.py preset=offline_96_curve
# samplers=[uniform,caps] final_suites=[val]): offline_96's cell trained to 6,400 stage II steps,
# its planner saved after 400, 800, 1,600 and 3,200 steps and every one evaluated on all of val
# (SR on val against stage II draws, with CIs: docs/results_offline_96_curve.md). The learning
# rate is constant, so the snapshot after n steps is the planner an n-step cell would train.
defaults:
  - offline_96
  - _self_
stage2:
  steps: 6400
offline:
  snapshots: [400, 800, 1600, 3200]
