# @package _global_
# The left end of offline_96's learning curve (scripts/benchmark.py preset=offline_96_curve_short
# samplers=[uniform,caps] final_suites=[val]): offline_96_curve's plateau is its first point
# (25,600 draws), so this curve looks below it: the planner after 50, 100 and 200 stage II steps
# and the final one after 400 (the same seeds draw the same batches: its last point is
# offline_96_curve's first, planner for planner).
defaults:
  - offline_96
  - _self_
stage2:
  steps: 400
offline:
  snapshots: [50, 100, 200]
