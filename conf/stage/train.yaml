defaults:
  - schema
name: train
