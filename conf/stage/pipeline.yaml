# The data pipeline end to end, each step on the output of the one before.
defaults:
  - schema
name: pipeline
steps: [meshes, analyze, label, scenes]
