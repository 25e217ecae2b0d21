# Light default for CPU machines: 6 mm voxels over the paper's workspace -> 64 x 64 x 48.
defaults:
  - schema
name: default
size_m: [0.384, 0.384, 0.288]
voxel_size_m: 0.006
truncation_m: 0.018
keep_after: [6, 11, 15, 20]
