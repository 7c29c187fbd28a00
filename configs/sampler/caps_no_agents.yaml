# CAPS ablation: no agents: cluster id = VQ code of the stage I ego token (agents removed from stage I).
# Drawn with CAPSPrioritizedSampler: priority n_c ** -alpha per cluster (alpha 1 = balanced).
name: caps_no_agents
num_clusters: 64
alpha: 1.0
beta: 0.0                 # importance-weight exponent (0: no weights, the paper's re-balancing)
weighting: inverse        # inverse | effective_number
unlabelled_priority: cluster
