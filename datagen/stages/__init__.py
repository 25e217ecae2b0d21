"""Stage registry: name -> module exposing ``run(cfg) -> Summary``. Imported lazily."""
from __future__ import annotations

import importlib

STAGE_MODULES = {
    "pipeline": ("datagen.stages.pipeline", "meshes -> analyze -> label -> scenes, end to end"),
    "meshes": ("datagen.stages.meshes", "prepare an object set: normalise, check, CoACD hulls, mass"),
    "analyze": ("datagen.stages.analyze", "antipodal contact pairs + FCL gripper collisions per mesh"),
    "label": ("datagen.stages.label", "physical validation of the candidates in MuJoCo (Franka hand)"),
    "scenes": ("datagen.stages.scenes", "tray scenes, multi-view depth, TSDF volumes, labelled pairs"),
    "preview": ("datagen.stages.preview", "PNG previews of a scene shard"),
    "train": ("datagen.stages.train", "train the contact point network on scene shards"),
    "eval": ("datagen.stages.eval", "single-grasp and clutter-removal evals on held-out objects"),
    "verify": ("datagen.stages.verify", "check a dataset: schema, checksums, counts, finite values"),
    "export": ("datagen.stages.export", "for external trainers: ACRONYM grasp files or Contact-GraspNet scenes (format=)"),
}


class StageUnavailable(RuntimeError):
    pass


def get_stage(name: str):
    if name not in STAGE_MODULES:
        raise KeyError(f"stage: unknown stage {name!r}; choose one of {sorted(STAGE_MODULES)}")
    module = STAGE_MODULES[name][0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            raise StageUnavailable(f"stage {name!r} is not implemented in this version") from None
        raise
