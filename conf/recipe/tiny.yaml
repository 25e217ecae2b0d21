# @package _global_
# A smoke run of every stage in minutes on a laptop CPU, NOT a dataset or a measurement: 2
# objects, 2 small scenes, a 3-level U-Net trained for one epoch, one clutter level of the eval
# with the CPN only. The README's quickstart runs with it (its test runs the quickstart as
# written); drop recipe=tiny for the demo set at its real size.
objects:
  count: 2
analyze:
  contacts: 400
label:
  pairs_per_object: 8
  angles_per_pair: 2
  trials: 2
scenes:
  num_scenes: 4
  scenes_per_shard: 1
  object_counts: [3]
  store_depth: true
volume:
  keep_after: [6]
camera:
  name: small
  width: 160
  height: 120
  frames: 8
train:
  epochs: 1
  channels: [4, 8, 16]
  feature_scales: 2
  pairs_per_volume: 32
  head_hidden: [16]
  num_workers: 0
eval:
  scenes: 1
  rounds: 1
  object_counts: [3]
  methods: [cpn]
  frames: 2
  strip: false
  failure_strips: 0
