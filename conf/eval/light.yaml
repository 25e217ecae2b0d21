# A smoke test of the eval for a CPU in a few minutes, NOT a measurement: both protocols at 5 and
# 10 objects, 2 single-grasp scenes and 1 clutter-removal round per level, closed-loop variants
# only. Intervals this wide say nothing about which method is better; use the default or
# eval=paper for figures.
defaults:
  - schema
name: light
scenes: 2
rounds: 1
object_counts: [5, 10]
single_shot: false
