# The shipped checkpoint's volume: 4 mm voxels over the paper's workspace -> 96 x 96 x 72, 12 mm
# truncation (3 voxels, as the light default). A measured compromise between the light 6 mm
# default (a 3 cm object spans 5 voxels) and the paper's 3 mm (2.4x the voxels of this one).
defaults:
  - schema
name: fine
size_m: [0.384, 0.384, 0.288]
voxel_size_m: 0.004
truncation_m: 0.012
keep_after: [6, 11, 15, 20]
