defaults:
  - schema
name: export
