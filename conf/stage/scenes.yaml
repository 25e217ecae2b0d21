defaults:
  - schema
name: scenes
