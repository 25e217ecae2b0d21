# The user's own meshes: every OBJ/STL/PLY (and URDF) under objects.path.
defaults:
  - schema
name: custom
kind: folder
count: 100000      # upper bound on how many files are imported
path: null         # required: objects.path=DIR
scale: 1.0
target_size_m: null
# meshes that are not closed solids: convert | repair | reject (README "Your own objects")
watertight: convert
convert_resolution: 5000
convert_tries: 2
convert_max_shift: 0.05
wall_thickness_m: 0.002
max_faces: 200000
