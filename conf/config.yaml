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

# Hydra's own settings. A single run writes under out= (hydra.run.dir=DIR is the same as
# out=DIR); each job of a -m sweep writes under its own hydra.sweep.dir/hydra.sweep.subdir,
# which becomes that job's out=. hydra.job.chdir=true runs in that folder.
hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
    name: datagen
