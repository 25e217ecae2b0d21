defaults:
  - schema
name: preview
