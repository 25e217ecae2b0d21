defaults:
  - schema
name: meshes
