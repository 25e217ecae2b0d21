# @package _global_
# The paper's data recipe: 191 primitives, 8000 tray scenes of 5/10/15/20 objects, 20 depth views
# per scene with volumes kept after 6/11/15/20 fused frames (frames 5/10/14/19 counted from 0),
# the 3 mm volume (128 x 128 x 96) and the paper's CPN widths. For a cluster: see
# scripts/project_cost.py for the core-hours this costs, projected from a tiny run of the same
# recipe (recipe=paper objects.count=4 scenes.num_scenes=4).
#   python -m datagen recipe=paper executor=ray            # meshes -> analyze -> label -> scenes
#   python -m datagen recipe=paper stage=train data=OUT/scenes/primitive
objects:
  name: primitive
  kind: primitive
  count: 191
scenes:
  num_scenes: 8000
  scenes_per_shard: 4
  object_counts: [5, 10, 15, 20]
volume:
  name: paper
  size_m: [0.384, 0.384, 0.288]
  voxel_size_m: 0.003
  truncation_m: 0.005
  keep_after: [6, 11, 15, 20]
camera:
  name: default
  width: 640
  height: 480
  frames: 20
train:
  preset: paper
