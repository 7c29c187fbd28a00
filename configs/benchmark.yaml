# scripts/bench_sampler.py: CAPSPrioritizedSampler vs TorchRL RandomSampler and PrioritizedSampler.
#   python scripts/bench_sampler.py                          # the issue's defaults (1M items)
#   python scripts/bench_sampler.py items=100000 repeats=5 output=bench.json
defaults:
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

items: 1000000          # buffer capacity, filled completely before timing
batch: 256              # sample batch size
clusters: 64            # number of clusters (Zipf-distributed sizes)
zipf: 1.0               # cluster size of rank r ~ r ** -zipf
write: 10000            # items per write in the online write + sample figure
update: 256             # items in the small-update figure
repeats: 15             # interleaved repeats per figure (median reported)
inner: 100              # calls per timed block for the sub-millisecond figures
write_repeats: 40       # repeats of the write + sample figure (covers several index rebuilds)
slow_repeats: 3         # repeats of PER's dumps + loads (seconds each)
per_alpha: 0.6
per_beta: 0.4
caps_alpha: 1.0
caps_beta: 0.0          # the CAPS defaults; caps_beta > 0 adds importance weights to the sample
seed: 0
threads: 1              # torch intra-op threads (0 = torch's default); 1 keeps a shared box fair
clock: process          # process (CPU time of this process) | wall; the JSON holds both
memory_probe: true      # resident memory of a fresh PER sampler's C++ trees, in a clean subprocess
output: null            # JSON path; null = table only

# a benchmark writes only what it is asked to: no outputs/ folder, no working-dir change
hydra:
  run:
    dir: .
  output_subdir: null
