# Held-out test set: random unions of overlapping primitives (non-convex).
defaults:
  - schema
name: procedural
kind: procedural
count: 100
