# The default eval, sized for a 2-core CPU in about a quarter of an hour: both protocols on the
# held-out procedural set (stage=eval's default objects) at 5, 10 and 20 objects, 4 single-grasp
# scenes and 1 clutter-removal round per level, the closed-loop variant of each method. The
# volume follows the CPN checkpoint (eval.volume=checkpoint: the shipped one is 4 mm). Rates come
# with their counts and 95 % intervals, which at this size are wide: eval=paper is the
# paper-sized run for a cluster, eval=light a smoke test.
defaults:
  - schema
name: default
scenes: 4
rounds: 1
object_counts: [5, 10, 20]
single_shot: false
