# scripts/evaluate.py: run a policy closed loop over a caps-bench suite.
# Schema (types, unknown keys = error): caps_rl/eval/config.py::EvalConfig.
#   python scripts/evaluate.py policy=expert suite=bench220 workers=2 output=results.json
#   python scripts/evaluate.py policy=constant_velocity suite=quick families=[cruise,cut_in] limit=4
#   python scripts/evaluate.py policy=checkpoint checkpoint=PATH perception=noisy noise.latency_frames=2
defaults:
  - evaluate_schema
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

policy: expert            # expert | idm | constant_velocity | checkpoint (with checkpoint=PATH)
checkpoint: null
suite: quick              # bench220 | quick | train_mix
families: null            # e.g. [cruise,hard_brake]; null = all families of the suite
limit: null               # the first n scenarios after the family filter, in suite order (a prefix: limit=11 of bench220 is 11 cruise)
seed: null                # train_mix only (default 0)
episodes: null            # train_mix only (default 200)
workers: 2
batch: 1            # scenarios a worker drives in lock-step (policy=checkpoint plans them in one batch)
output: null              # results JSON (atomic write); null = table only
progress: true
video: false              # GIFs of failed scenarios in video_dir (default <output>_videos/)
video_dir: null
perception: privileged    # policy=checkpoint: privileged | noisy (the detector + tracker; noise.* as in
                          # continual_train.yaml, defaults in caps_rl/sim/perception.py::NoiseParams)

# an evaluation writes only what it is asked to: no outputs/ folder, no working-dir change
hydra:
  run:
    dir: .
  output_subdir: null
