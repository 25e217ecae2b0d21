defaults:
  - schema
name: process
