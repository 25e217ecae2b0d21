defaults:
  - schema
name: serial
