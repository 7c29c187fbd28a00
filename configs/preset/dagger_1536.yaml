# @package _global_
# DAgger at the labels of the 1,536 rung (scripts/benchmark.py preset=dagger_1536
# samplers=[uniform,caps] final_suites=[val]): the bench cell's round (stage I 150 steps and a
# relabel of the buffer, stage II 400 x 64 draws, the expert mixed in by beta) for 16 rounds of 96
# episodes, so the final buffer holds as many expert-labelled samples as the first 1,536 episodes of
# train_mix_6144_s0 (about 94k; the buffer's 100k capacity keeps them all). The report sets its
# cells beside offline_1536's (docs/results.md, "DAgger against behaviour cloning at equal
# labels"), as it sets the bench cells (4 x 24 = 96 episodes) beside offline_96's.
defaults:
  - bench
  - _self_
rounds: 16
collect:
  episodes_per_round: 96
