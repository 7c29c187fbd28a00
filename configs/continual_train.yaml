# scripts/continual_train.py: the continual DAgger run (collect -> stage I -> stage II -> eval -> checkpoint).
# Schema (types, ranges, unknown keys = error): caps_rl/config.py::TrainConfig.
#   python scripts/continual_train.py                                  # the default: <= 10 min on 2 cores
#   python scripts/continual_train.py rounds=10 run_dir=runs/r10 collect.workers=4 eval.limit=null
#   python scripts/continual_train.py sampler.name=uniform logger.mode=disabled
#   python scripts/continual_train.py collect.backend=ray collect.ray_address=auto
# Re-running with the same run_dir resumes after its last complete round (resume=true insists on it).
# The default is sized by measurement on the 2-core dev machine (<= 5 min, >= 50 % SR on val):
# a small model, 8 episodes and 300 x 64 stage II draws a round, val cut to one scenario per family
# after every round and all 110 val scenarios at the end.
defaults:
  - continual_train_schema
  - _self_
  - preset: null        # configs/preset/*.yaml: a named budget (bench, smoke) over these defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

rounds: 3
run_dir: runs/continual
resume: null          # null: resume if run_dir has a checkpoint; true: must; false: must not
seed: 0
device: cpu           # stages I, II, relabelling; collection workers' planner (process backend)
threads: 1            # torch threads of the trainer (0: torch default); 1 is fastest on shared cores
progress: true
keep_checkpoints: 2
# what the learner's scenes show of the other agents (collection and every evaluation):
# privileged = the truth | noisy = a camera-like detector + tracker (caps_rl/sim/perception.py);
# the expert and its labels always see the truth. noise.* (units, sources: README) apply to noisy.
perception: privileged
noise:
  range_m: 50.0                   # [m] nothing farther is detected (nuScenes car class range)
  p_detect_near: 0.95             # [-] detection probability at 0 m, fully visible
  p_detect_far: 0.60              # [-] ... at range_m (linear in between)
  occlusion: true                 # nearer objects hide farther ones (angular extent seen from the ego)
  visible_full: 0.6               # [-] visible fraction from which occlusion no longer lowers detection
  pos_sigma0_m: 0.10              # [m] position error std at 0 m (radial and tangential)
  pos_sigma_radial_per_m: 0.015   # [m/m] radial (depth) std growth per metre of range
  pos_sigma_tangential_per_m: 0.004  # [m/m] tangential std growth per metre of range
  heading_sigma_rad: 0.09         # [rad] (car AOE 0.073 rad = mean |error|)
  speed_sigma_mps: 0.20           # [m/s] (car AVE 0.248 m/s = mean velocity error norm)
  size_sigma_rel: 0.065           # [-] relative length / width error (car ASE 0.155)
  fp_per_frame: 0.5               # [1/frame] false positives (Poisson), car-sized, on lanes in range
  fp_lateral_sigma_m: 0.5         # [m] their offset from the lane centre
  latency_frames: 1               # [frames of 0.2 s] frame t shows the truth of frame t - latency
  id_switch_prob: 0.01            # [1/frame] per detected object: swap ids with a neighbour or a fresh id
  id_switch_radius_m: 8.0         # [m] swap partner within this distance
  max_missed_frames: 2            # [frames] a track survives this many misses in a row

collect:
  workers: 2
  backend: process    # process | ray
  ray_address: null   # ray only; null starts a local Ray instance
  episodes_per_round: 8
  envs_per_worker: 1  # envs a worker steps together; the learner plans for them in one batch
  max_worker_restarts: 4
  max_episode_s: null  # cap on scenario time limits [s] (smoke runs); null: the scenarios' own (15-20 s)
  beta:
    schedule: exponential   # constant | linear | exponential (beta = 1 in round 0 always)
    value: 0.5
    decay: 0.5
    decay_rounds: 4
    min: 0.0
  # selective capture (caps_rl/data/selective.py): a new sample of cluster c enters the buffer with
  # probability clamp(target_share / share_c, min_keep, 1), share_c = c's share of the buffer now;
  # round 0 (no clusters yet) keeps everything. Draws are a function of (seed, episode, step).
  selective:
    enabled: false
    target_share: 0.05  # clusters under this share of the buffer keep every new sample
    min_keep: 0.1       # the keep probability of a dominant cluster never falls below this
    labeler: auto       # auto: the sampler's cluster ids, or (uniform, per) a CAPS stage I fitted
                        # for capture only; sampler: the sampler's own ids only (uniform/per: error)

buffer:
  capacity: 100000    # [samples] when full, the writer overwrites the oldest slot (round robin)

sampler:
  name: caps          # caps | caps_no_agents | caps_no_agents_map | caps_oracle | uniform | endpoint | anchor | per
  num_clusters: 64
  alpha: 1.0
  beta: 0.0
  weighting: inverse  # inverse | effective_number | nested (two-level ids: priority on the inner
                      # cluster within the outer one, sampler.nested_inner per outer; model.quantizer=rvq)
  nested_inner: 8
  effective_number_beta: 0.999
  unlabelled_priority: cluster

model:
  encoder:
    d_model: 32
    n_heads: 4
    n_layers: 2
    subgraph_layers: 2
    dim_feedforward: 64
  decoder:
    hidden: 32
    target_hidden: 32
    n_top_targets: 6
    map_point_stride: 4
  # stage I's quantiser on the ego token, whose code ids are the CAPS clusters:
  #   vq  = the paper's VQ-VAE codebook (model.vq: EMA, k-means init, dead-code restart)
  #   fsq = finite scalar quantisation (Mentzer et al. 2023; model.fsq): z -> len(levels) scalars,
  #         each bounded and rounded to its level count; prod(levels) codes, no codebook loss, no
  #         dead codes. prod(levels) must equal sampler.num_clusters for the caps samplers, e.g.
  #         model.quantizer=fsq model.fsq.levels=[4,4,4] (64), or [2,4] with sampler.num_clusters=8
  quantizer: vq
  vq:
    n_codes: ${sampler.num_clusters}
    init_batches: 4     # k-means init on 4 batches (>= num_clusters samples)
    dead_after: 5       # short rounds: restart unused codes quickly (else the codebook collapses)
    restart: recent     # a dead code restarts on: recent (random newest encoder outputs) | worst
                        # (the stored outputs worst covered by the live codes, spread greedily)
    dead_after_samples: 0  # > 0: dead after this many training samples unassigned (not dead_after
                        # steps): a round's worth (e.g. 4800 = 150 x 32) lets a small code live
  rvq:                  # model.quantizer=rvq: a two-level codebook, outer x inner = num_clusters
    outer: 8            # codes of the token (each level a VQ with the model.vq settings)
    inner: 8            # codes of what the outer code leaves; with sampler.weighting=nested and
                        # sampler.nested_inner=8 the priority is on the inner code within the outer
  fsq:
    levels: [4, 4, 4]   # L_i per projected dim; even L is offset by half a step as in the paper
    live_window: 5      # [stage I steps] a code used this recently counts as live (like dead_after)
  vq_weight: 1.0        # weight of the quantiser's loss (VQ: recon + commitment; FSQ: recon)
  # what stage I's code encodes: the ego future it sees and rebuilds, hindsight (the executed
  # trajectory, the paper's) | expert (the privileged expert's plan at the state); conditional VQ:
  # the decoder also gets a stop-gradient past-only token, so the code carries what the past does
  # not predict
  stage1_future: hindsight
  conditional: false

stage1:
  every: 1
  steps: 60
  batch_size: 32
  lr: 0.001
  relabel_batch_size: 256

stage2:
  steps: 300
  batch_size: 64
  lr: 0.001

eval:
  every: 1
  suite: val          # choices are made on val; quick is a subset of bench220 (the test set)
  limit: 11           # n scenarios round-robin over the families (per family): 11 = one of every family; null = all 110
  final: true         # final_suite once at the end
  final_suite: val    # bench220 only for the final tables (scripts/benchmark.py)
  final_limit: null   # cut final_suite to n scenarios (round-robin over families); null = all
  workers: 2
  batch: 8            # scenarios a worker drives in lock-step (the planner plans them in one batch)
  videos: 1
  probes: true        # a key-frame probe PNG of each failure video (needs a stage I)
  keyframes:          # the probe's key-frame rule: modified z-score of |z_q(t) - z_q(t-1)|
    signal: quantised # quantised (z_q) | continuous (z_e)
    z_threshold: 3.5
    min_gap_s: 1.0

logger:
  mode: null          # offline | online | disabled; null: $WANDB_MODE, else offline
  project: caps-rl
  dir: null           # default: run_dir

# an offline grid cell on a fixed dataset (set by the offline presets, configs/preset/offline_*.yaml;
# scripts/benchmark.py runs them; continual_train.py refuses a set offline.dataset)
offline:
  dataset: null         # a scripts/collect.py dataset: name under $CAPS_RL_DATA (default data/) or path
  episodes: null        # its first n episodes (null: all)
  build: null           # the command that builds it (said when it is missing)
  uniform_first: 0.0    # deferred re-weighting: this fraction of stage II draws uniformly first
  snapshots: []         # learning curve: stage II steps after which the planner is also saved (val-evaluated)
  stage1_save_every: 1000  # [steps] stage I's progress checkpoint (a crash redoes at most this many; 0: none)

# a run writes only into run_dir: no outputs/ folder, no working-dir change
hydra:
  run:
    dir: .
  output_subdir: null
