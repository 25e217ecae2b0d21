# The user's own meshes: every OBJ/STL/PLY (and URDF) under objects.path.
defaults:
  - schema
name: custom
kind: folder
count: 100000      # upper bound on how many files are imported
path: null         # required: objects.path=DIR
scale: 1.0
target_size_m: null
