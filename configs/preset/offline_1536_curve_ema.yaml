# @package _global_
# offline_1536_curve with a weight average over stage II (stage2.ema_decay 0.99, about the last 100
# steps; the deployed and snapshot planners are the average): does it steady the val learning curve,
# whose SR moves 15 to 30 points between snapshots at a constant learning rate? Measured on val only.
defaults:
  - offline_1536_curve
  - _self_
stage2:
  ema_decay: 0.99
