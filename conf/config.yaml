# The embedded default: `python -m datagen` runs the whole data pipeline on a small demo set.
defaults:
  - config_schema
  - stage: pipeline
  - objects: demo
  - gripper: franka
  - volume: default
  - camera: default
  - executor: process
  - eval: default
  - recipe: null            # recipe=paper: the paper's data recipe (conf/recipe/paper.yaml)
  - _self_

out: outputs      # output root: <out>/<stage>/<set>/...
seed: 0           # global seed; every unit derives its own (SeedSequence of seed, stage, unit)
