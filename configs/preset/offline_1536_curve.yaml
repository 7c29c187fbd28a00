# @package _global_
# The learning curve that sizes offline_1536's stage II (scripts/benchmark.py
# preset=offline_1536_curve samplers=[uniform,caps] final_suites=[val]): offline_1536's cell
# trained to 800 stage II steps at batch 64 (51.2k draws, about 0.54 passes over its 94.4k
# samples), its planner saved after 50, 100, 200 and 400 steps and every one evaluated on all of
# val. The 96 and 384 rungs both peak at 12.8k draws (200 steps) and fall after it, so this curve
# starts below that point and reaches 4x past it: 3.2k, 6.4k, 12.8k, 25.6k and 51.2k draws.
defaults:
  - offline_1536
  - _self_
stage2:
  steps: 800
offline:
  snapshots: [50, 100, 200, 400]
