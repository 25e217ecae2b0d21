# A small eval for a 2-core CPU in minutes: both protocols at 5 and 10 objects, 3 single-grasp
# scenes and 1 clutter-removal round per level (rates with wide intervals: a smoke test of the
# protocols, not the paper's figures). Objects: the held-out procedural set (stage=eval's default).
defaults:
  - schema
name: default
