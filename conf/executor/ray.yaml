defaults:
  - schema
name: ray
