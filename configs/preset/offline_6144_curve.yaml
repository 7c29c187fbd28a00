# @package _global_
# The learning curve that sizes offline_6144's stage II (scripts/benchmark.py
# preset=offline_6144_curve samplers=[uniform,caps] final_suites=[val]): offline_6144's cell
# trained to 800 stage II steps at batch 64 (51.2k draws, about 0.14 passes over its samples), its
# planner saved after 50, 100, 200 and 400 steps and every one evaluated on all of val. The 96, 384
# and 1,536 rungs all peak at 12.8k draws (200 steps), so this curve has the 1,536 curve's points:
# 3.2k, 6.4k, 12.8k, 25.6k and 51.2k draws.
defaults:
  - offline_6144
  - _self_
stage2:
  steps: 800
offline:
  snapshots: [50, 100, 200, 400]
