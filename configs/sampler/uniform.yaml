# Baseline: TorchRL RandomSampler (every stored sample equally likely).
name: uniform
