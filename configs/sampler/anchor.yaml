# Baseline: cluster id = scikit-learn k-means (K = num_clusters) on the expert plan's 15 waypoints (3 s);
# drawn with the same CAPSPrioritizedSampler as caps (only the ids differ).
name: anchor
num_clusters: 64
alpha: 1.0
beta: 0.0
weighting: inverse
unlabelled_priority: cluster
