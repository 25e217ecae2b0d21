defaults:
  - schema
name: analyze
