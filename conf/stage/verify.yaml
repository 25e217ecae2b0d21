defaults:
  - schema
name: verify
