# A handful of primitives: the embedded default's object set (a few minutes end to end).
defaults:
  - schema
name: demo
kind: primitive
count: 6
