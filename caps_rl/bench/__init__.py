"""Benchmarks as library code; `scripts/bench_*.py` only parse their arguments and call these.

- `timing`: the one place that times: interleaved repeats on two clocks (process CPU and wall),
  a stopwatch for one-off spans, medians.
- `report`: the one place that prints tables and writes JSON.
- `sampler`, `collect`, `expert`, `train`, `eval`: what each benchmark measures.
"""
