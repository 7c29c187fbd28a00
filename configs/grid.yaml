# scripts/benchmark.py: the benchmark grid (cells = samplers x seeds on one preset) and its report.
#   python scripts/benchmark.py preset=bench samplers=[uniform,endpoint,anchor,per,caps] seeds=[0,1,2]
#   python scripts/benchmark.py report preset=bench
# Schema: caps_rl/experiments/grid.py::GridConfig (OmegaConf: `preset` is this file's key, while the
# preset itself is the config group configs/preset/ of continual_train). Finished cells are skipped.

action: run
preset: bench
samplers: [expert, uniform, endpoint, anchor, per, caps]
seeds: [0, 1, 2]
perception: privileged     # privileged | noisy (cells <variant>_seed<k>_noisy: trained and evaluated on the
                           # noisy detector + tracker of caps_rl/sim/perception.py; no expert cell)
final_suites: [bench220]   # [val] for the CAPS settings sweep: choices are made on val only
final_limit: null
eval_workers: 2
eval_batch: 8             # scenarios a worker drives in lock-step (one batched planner call)
results_dir: results
runs_dir: runs/benchmark
docs: docs/results.md
overrides: []
# a variant = a name for continual_train overrides; a plain sampler name is sampler.name=<name>
variants:
  # Table I's CAPS: the caps_*_ema setting with the highest mean val SR over seeds 0-2 (the rule fixed
  # before seed 2 was in; docs/results.md, "CAPS settings on val"): alpha 0.5, inverse weighting. The
  # weight average was rejected by the same sweep (uniform_ema below uniform, wider spread), so no EMA.
  caps: [sampler.name=caps, sampler.alpha=0.5]
  # Table II: the same CAPS setting with context removed from the stage I encoder (caps_rl/clustering/registry.py)
  caps_no_agents: [sampler.name=caps_no_agents, sampler.alpha=0.5]
  caps_no_agents_map: [sampler.name=caps_no_agents_map, sampler.alpha=0.5]
  caps_alpha0.25: [sampler.name=caps, sampler.alpha=0.25]
  caps_alpha0.5: [sampler.name=caps, sampler.alpha=0.5]
  caps_alpha1: [sampler.name=caps, sampler.alpha=1.0]
  caps_effective_number: [sampler.name=caps, sampler.weighting=effective_number]
  # the weight-average check on val (stage2.ema_decay; results/val/): the same cells with EMA
  uniform_ema: [sampler.name=uniform, stage2.ema_decay=0.995]
  caps_alpha1_ema: [sampler.name=caps, sampler.alpha=1.0, stage2.ema_decay=0.995]
  caps_alpha0.5_ema: [sampler.name=caps, sampler.alpha=0.5, stage2.ema_decay=0.995]
  caps_effective_number_ema: [sampler.name=caps, sampler.weighting=effective_number, stage2.ema_decay=0.995]
  # FSQ against the VQ: Table I's CAPS with the finite scalar quantiser (levels [4,4,4] = 64 codes)
  caps_fsq: [sampler.name=caps, sampler.alpha=0.5, model.quantizer=fsq]
  # selective capture at equal buffer size: a 3,000-sample buffer (a bench cell collects about
  # 7,200), filled by plain or selective collection, trained on with uniform or Table I's CAPS draws
  uniform_cap3k: [sampler.name=uniform, buffer.capacity=3000]
  caps_cap3k: [sampler.name=caps, sampler.alpha=0.5, buffer.capacity=3000]
  uniform_cap3k_selective: [sampler.name=uniform, buffer.capacity=3000, collect.selective.enabled=true]
  caps_cap3k_selective: [sampler.name=caps, sampler.alpha=0.5, buffer.capacity=3000, collect.selective.enabled=true]
  # why CAPS does not win: the same CAPS sampler on privileged clusters, one per (family,
  # expert-critical frame) pair (caps_rl/clustering/oracle.py): a stage I that separated the rare
  # situations perfectly. Rare families are 7 % of a buffer; these ids raise them to 22 % of the draws
  # at alpha 0.5 and 45 % at alpha 1, where the VQ's leave them at 7 %.
  caps_oracle: [sampler.name=caps_oracle, sampler.alpha=0.5]
  # deferred re-weighting (offline presets): uniform draws for the first half of stage II, then CAPS
  caps_deferred: [sampler.name=caps, sampler.alpha=0.5, offline.uniform_first=0.5]
  caps_oracle_deferred: [sampler.name=caps_oracle, sampler.alpha=0.5, offline.uniform_first=0.5]
  # stage I designs (buffer_composition.py data=... variants=... scores them offline first)
  caps_restart: [sampler.name=caps, sampler.alpha=0.5, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_cvq: [sampler.name=caps, sampler.alpha=0.5, model.conditional=true]
  caps_expert: [sampler.name=caps, sampler.alpha=0.5, model.stage1_future=expert]
  caps_cvq_restart: [sampler.name=caps, sampler.alpha=0.5, model.conditional=true, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_expert_restart: [sampler.name=caps, sampler.alpha=0.5, model.stage1_future=expert, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_cvq_expert: [sampler.name=caps, sampler.alpha=0.5, model.conditional=true, model.stage1_future=expert]
  caps_rvq: [sampler.name=caps, sampler.alpha=0.5, model.quantizer=rvq, sampler.weighting=nested]
  caps_rvq_restart: [sampler.name=caps, sampler.alpha=0.5, model.quantizer=rvq, sampler.weighting=nested, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_expert_rvq: [sampler.name=caps, sampler.alpha=0.5, model.stage1_future=expert, model.quantizer=rvq, sampler.weighting=nested]
  caps_expert_rvq_restart: [sampler.name=caps, sampler.alpha=0.5, model.stage1_future=expert, model.quantizer=rvq, sampler.weighting=nested, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_cvq_expert_rvq_restart: [sampler.name=caps, sampler.alpha=0.5, model.conditional=true, model.stage1_future=expert, model.quantizer=rvq, sampler.weighting=nested, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_cvq_expert_restart: [sampler.name=caps, sampler.alpha=0.5, model.conditional=true, model.stage1_future=expert, model.vq.restart=worst, model.vq.dead_after_samples=4800]
  caps_oracle_alpha1: [sampler.name=caps_oracle, sampler.alpha=1.0]
  # an open question: does a larger planner turn the oracle's trade into a gain? The bench budget
  # with every width of the run's model doubled (129k parameters against 36k), uniform against caps_oracle
  uniform_d64: [sampler.name=uniform, model.encoder.d_model=64, model.encoder.dim_feedforward=128, model.decoder.hidden=64, model.decoder.target_hidden=64]
  caps_oracle_d64: [sampler.name=caps_oracle, sampler.alpha=0.5, model.encoder.d_model=64, model.encoder.dim_feedforward=128, model.decoder.hidden=64, model.decoder.target_hidden=64]
