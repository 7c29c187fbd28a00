# Control: cluster id = (scenario family, expert-critical frame) from privileged metadata, 22 clusters;
# drawn with the same CAPSPrioritizedSampler as caps (caps_rl/clustering/oracle.py says why).
name: caps_oracle
num_clusters: 64
alpha: 1.0
beta: 0.0
weighting: inverse
unlabelled_priority: cluster
