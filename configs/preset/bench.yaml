# @package _global_
# The budget of every cell of the benchmark tables (scripts/benchmark.py preset=bench).
# PROVISIONAL: the issue-9 four-run budget (12 to 14 min a run on the 2-core machine) until the
# learning curve on val sizes it; docs/results.md says which budget its cells ran with.
rounds: 6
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
  suite: val      # the learning curve during training is on val, never on bench220 / quick
  every: 2
  limit: null
  workers: 2
  videos: 0
logger:
  mode: disabled
