"""Exports for external trainers: the ACRONYM grasp layout and a point-cloud scene layout.

``datagen.exports.naming``: categories, file names and mesh copies shared by both;
``datagen.exports.acronym``: per-object grasp files in the ACRONYM layout;
``datagen.exports.scenes``: per-scene files in the Contact-GraspNet ``scene_contacts`` layout;
``datagen.exports.check``: ``stage=verify`` on an export folder.
The stage ``datagen.stages.export`` lists the units and calls these.
"""
