# The paper's protocols at the paper's size, for a cluster (executor=ray): Table 1 with 1000
# independent scenes per clutter level (one grasp each), Table 2 with 100 clutter-removal rounds
# per level, 5/10/15/20 objects, the 20 views of the scene protocol. 4400 units (one per scene
# and protocol) spread over the executor's workers; each writes its own rounds/<id>.json as it
# finishes and a re-run merges what is done. Pair with the checkpoint's volume (volume=paper for a 3 mm CPN).
defaults:
  - schema
name: paper
scenes: 1000
rounds: 100
object_counts: [5, 10, 15, 20]
frames: 20
strip: true
