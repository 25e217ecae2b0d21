defaults:
  - schema
name: label
