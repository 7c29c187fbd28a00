# scripts/collect.py: expert-driven episodes of a suite into a sharded dataset directory
# (caps_rl/data/dataset.py); any prefix of it loads as one TorchRL buffer.
# Schema (types, unknown keys = error): caps_rl/train/offline.py::CollectRunConfig.
#   python scripts/collect.py suite=train_mix episodes=300 workers=2 output=data/train_mix
defaults:
  - collect_schema
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

output: ???               # buffer directory (re-run the same command to resume)
suite: train_mix          # train_mix | bench220 | quick
episodes: 200             # train_mix: episodes drawn (seed below)
seed: 0
families: null            # e.g. [cruise,cut_in]
limit: null
workers: 2                # 0 = in this process
backend: process          # process | ray (local Ray instance unless ray_address)
ray_address: null
envs_per_worker: 1        # envs each worker steps together
max_worker_restarts: 4    # collectors rebuilt after a worker process died, at most
capacity: null            # most samples the dataset may hold; null: no cap
save_every: 25            # [episodes] per shard, written once when complete (what a crash can lose)
max_episode_s: null       # cap on the scenarios' time limits [s] (smoke runs); null = theirs
overwrite: false
perception: privileged    # privileged | noisy: the agents of the stored scenes (the expert drives on
                          # the truth and labels stay privileged); noise.* as in continual_train.yaml
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
