# The paper's training set: ~200 primitive-shaped objects (boxes, spheres, cylinders, blocks).
defaults:
  - schema
name: primitive
kind: primitive
count: 200
