# Baseline: cluster id = scikit-learn k-means (K = num_clusters) on the expert plan's first and last point;
# drawn with the same CAPSPrioritizedSampler as caps (only the ids differ).
name: endpoint
num_clusters: 64
alpha: 1.0
beta: 0.0
weighting: inverse
unlabelled_priority: cluster
