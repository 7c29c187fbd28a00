# Baseline: TorchRL PrioritizedSampler, priority = per-sample imitation loss (updated every step).
name: per
per_alpha: 0.6
per_beta: 0.4             # importance weights (priority_weight) applied to the loss
per_eps: 1.0e-6
