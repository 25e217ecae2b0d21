# The paper's volume: 3 mm voxels over 0.384 x 0.384 x 0.288 m -> 128 x 128 x 96, 5 mm truncation.
defaults:
  - schema
name: paper
size_m: [0.384, 0.384, 0.288]
voxel_size_m: 0.003
truncation_m: 0.005
keep_after: [6, 11, 15, 20]
