defaults:
  - schema
name: eval
