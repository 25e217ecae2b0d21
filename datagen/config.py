"""Configuration schema: the root :class:`Config` nesting one dataclass per section, registered
in Hydra's ConfigStore (a group's options in ``conf/<group>/`` extend its section's schema).

Each component owns its section, beside its code, read there directly: ``objects`` in
:mod:`meshes.config`, ``analyze`` and ``label`` in :mod:`labeling.config`, ``train`` and
``eval`` in :mod:`training.config`; the core's sections (``stage``, ``gripper``, ``volume``,
``camera``, ``executor``, ``scenes``, ``export``) are here. All of them are importable from here
too. ``validate(cfg)`` checks every value at start-up and raises :class:`ConfigError` naming the
key, before any work is done. Each section's ``check()`` returns ``[(key, message), ...]`` for
its own fields; ranges of single values are declared on the fields (:func:`bounded`).

This module is the one place where the core imports the components: exactly their config
modules, which import nothing of the project but :mod:`datagen.configbase`.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any, ClassVar, List, Optional

from datagen.configbase import ConfigError, bound_problems, bounded, check_positive, check_range
from labeling.config import AnalyzeConfig, LabelConfig
from meshes.config import ObjectsConfig
from training.config import EvalConfig, TrainConfig

STAGES = ["pipeline", "meshes", "analyze", "label", "scenes", "preview", "train", "eval", "verify", "export", "vgndata"]
GROUPS = ["stage", "objects", "gripper", "volume", "camera", "executor", "eval", "recipe"]


@dataclass
class StageConfig:
    name: str = "pipeline"
    # stages the pipeline runs, in order (only used by stage=pipeline)
    steps: List[str] = field(default_factory=lambda: ["meshes", "analyze", "label", "scenes"])

    def check(self):
        out = []
        if self.name not in STAGES:
            out.append(("stage", f"unknown stage {self.name!r}; choose one of {STAGES}"))
        for s in self.steps:
            if s not in STAGES or s == "pipeline":
                out.append(("stage.steps", f"unknown step {s!r}"))
        return out


SHIPPED_GRIPPERS = ["franka", "robotiq_2f85"]  # conf/gripper/<name>.yaml, meshes in datagen/assets/
LINKAGE_KEYS = ["pivot_y", "pivot_z", "link_y", "link_z", "pad_offset", "follower_y", "follower_z"]


@dataclass
class GripperSimConfig:
    """The gripper's MuJoCo model parameters (:class:`datagen.gripper.SimModel`; the Franka hand's)."""

    hand_mass_kg: float = bounded(0.73, gt=0)
    hand_inertia: List[float] = field(default_factory=lambda: [0.001, 0.0025, 0.0017])
    hand_com: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.03])
    finger_mass_kg: float = bounded(0.015, gt=0)
    finger_inertia: List[float] = field(default_factory=lambda: [2.4e-6, 2.4e-6, 1.0e-6])
    finger_com: List[float] = field(default_factory=lambda: [0.0, 0.01, 0.03])
    finger_armature: float = bounded(0.3, ge=0)
    finger_damping: float = bounded(350.0, gt=0)
    friction: List[float] = field(default_factory=lambda: [0.8, 0.005, 0.0001])
    servo_kp: float = bounded(4000.0, gt=0)
    link_mass_kg: float = bounded(0.03, gt=0)

    def check(self):
        out = []
        for k in ("hand_inertia", "hand_com", "finger_inertia", "finger_com", "friction"):
            if len(getattr(self, k)) != 3:
                out.append((f"gripper.sim.{k}", f"must have 3 values, got {list(getattr(self, k))!r}"))
        return out


@dataclass
class GripperConfig:
    """The gripper description's config entry (``conf/gripper/<name>.yaml``): ``name`` one of
    :data:`SHIPPED_GRIPPERS` (its meshes in ``datagen/assets/<assets>``), or ``file`` with
    ``path`` a user's gripper YAML naming an MJCF (:mod:`datagen.gripperfile`), whose values
    replace the geometry and model keys here."""

    name: str = "franka"
    max_opening_m: float = bounded(0.08, gt=0)
    finger_travel_m: float = bounded(0.04, gt=0)
    finger_base_z_m: float = 0.0584
    fingertip_depth_m: float = bounded(0.1034, gt=0)
    clearance_m: float = bounded(0.005, ge=0)  # fingers open to width + 2 * clearance (capped at max)
    grip_force_n: float = bounded(70.0, gt=0)  # total closing force of both fingers
    kinematics: str = "slide"  # slide | parallelogram (datagen.gripper)
    linkage: List[float] = field(default_factory=list)  # parallelogram: LINKAGE_KEYS, m
    assets: str = "franka_hand"  # datagen/assets/<assets>/collision (and visual/) meshes
    export_name: str = "panda"  # the name exports give the gripper (ACRONYM's gripper/type)
    path: str = ""  # gripper=file: the gripper's YAML
    sim: GripperSimConfig = field(default_factory=GripperSimConfig)

    def check(self):
        out = []
        if self.name not in SHIPPED_GRIPPERS + ["file"]:
            out.append(("gripper.name", f"unknown gripper {self.name!r}; available: {SHIPPED_GRIPPERS + ['file']}"))
            return out
        if self.name == "file" and not self.path:
            out.append(("gripper.path", "gripper=file needs gripper.path=<the gripper's YAML>"))
            return out
        if self.name != "file" and self.kinematics == "parallelogram" and len(self.linkage) != len(LINKAGE_KEYS):
            out.append(("gripper.linkage", f"must have {len(LINKAGE_KEYS)} values {LINKAGE_KEYS}, got {list(self.linkage)!r}"))
            return out
        out.extend(self.sim.check())
        if out:
            return out
        try:
            problems = self.model().check()
        except ConfigError as e:
            return [("gripper.path", str(e))]
        out.extend(("gripper", p) for p in problems)
        return out

    def resolve(self) -> None:
        """``gripper=file``: the stroke, depths, kinematics and name read from the file into this
        entry (so every stage, and the config hash, sees them)."""
        if self.name != "file":
            return
        g = self.model()
        self.max_opening_m = g.max_opening_m
        self.finger_travel_m = g.finger_travel_m
        self.finger_base_z_m = g.finger_base_z_m
        self.fingertip_depth_m = g.fingertip_depth_m
        self.kinematics = g.kinematics
        self.linkage = [getattr(g.linkage, k) for k in LINKAGE_KEYS] if g.linkage is not None else []
        self.export_name = g.export_name

    def model(self):
        """The :class:`datagen.gripper.Gripper` this entry describes (built once per entry)."""
        d = asdict(self)
        if self.name == "file":  # the file holds the rest (resolve() copies it here)
            d = {"name": "file", "path": self.path, "sim": d["sim"]}
        return _gripper_model(json.dumps(d, sort_keys=True))


def _gripper_from_entry(d: dict):
    from datagen.gripper import ASSETS_ROOT, Gripper, Linkage, SimModel

    if d["name"] == "file":
        from datagen.gripperfile import load_gripper_file

        return load_gripper_file(d["path"], d)
    sim_values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d["sim"].items()}
    sim = SimModel(**sim_values)
    root = ASSETS_ROOT / d["assets"]
    visual = root / "visual"
    return Gripper(
        name=d["name"],
        max_opening_m=d["max_opening_m"],
        finger_travel_m=d["finger_travel_m"],
        finger_base_z_m=d["finger_base_z_m"],
        fingertip_depth_m=d["fingertip_depth_m"],
        collision_dir=root / "collision",
        visual_dir=visual if visual.is_dir() else None,
        kinematics=d["kinematics"],
        linkage=Linkage(*map(float, d["linkage"])) if d["kinematics"] == "parallelogram" else None,
        sim=sim,
        export_name=d["export_name"],
    )


_GRIPPER_MODELS: dict = {}


def _gripper_model(key: str):
    if key not in _GRIPPER_MODELS:
        _GRIPPER_MODELS[key] = _gripper_from_entry(json.loads(key))
    return _GRIPPER_MODELS[key]


@dataclass
class VolumeConfig:
    name: str = "default"
    size_m: List[float] = field(default_factory=lambda: [0.384, 0.384, 0.288])  # x, y, z above the tray floor
    voxel_size_m: float = bounded(0.006, gt=0)
    truncation_m: float = bounded(0.018, gt=0)
    keep_after: List[int] = field(default_factory=lambda: [6, 11, 15, 20])  # frames fused per kept volume
    device: str = "auto"  # auto | cpu | cuda
    # voxel layers below the tray floor (origin z = -floor_voxels * voxel_size_m), so the floor's
    # zero crossing lies between voxel centres and is part of the fused surface
    floor_voxels: int = 2
    slab_voxels: int = bounded(8, ge=1)  # CPU fusion works on x-slabs this thick (cache-sized)

    @property
    def shape(self) -> tuple:
        return tuple(int(round(s / self.voxel_size_m)) for s in self.size_m)

    def check(self):
        out = []
        if len(self.size_m) != 3:
            out.append(("volume.size_m", f"must have 3 values, got {list(self.size_m)!r}"))
        for i, s in enumerate(self.size_m):
            check_positive(s, f"volume.size_m[{i}]", out)
        if not self.keep_after or any(k < 1 for k in self.keep_after) or list(self.keep_after) != sorted(set(self.keep_after)):
            out.append(("volume.keep_after", f"must be increasing frame counts >= 1, got {list(self.keep_after)!r}"))
        if self.device not in ("auto", "cpu", "cuda"):
            out.append(("volume.device", f"must be auto, cpu or cuda, got {self.device!r}"))
        if self.floor_voxels < 0:
            out.append(("volume.floor_voxels", f"must be >= 0, got {self.floor_voxels}"))
        return out


@dataclass
class CameraConfig:
    name: str = "default"
    width: int = bounded(640, ge=1)
    height: int = bounded(480, ge=1)
    fov_y_deg: float = 42.0
    near_m: float = bounded(0.1, gt=0)
    far_m: float = 2.0
    frames: int = bounded(20, ge=1)
    first_height_m: float = 0.67
    radius_m: List[float] = field(default_factory=lambda: [0.5, 0.7])
    polar_deg: List[float] = field(default_factory=lambda: [0.0, 45.0])
    noise: bool = True  # Kinect-style axial/lateral noise and dropout
    noise_axial_m: float = bounded(0.0012, ge=0)  # at 1 m; grows quadratically with depth
    noise_lateral_px: float = bounded(0.5, ge=0)
    dropout: float = 0.01
    target_z_m: float = 0.0  # cameras look at (0, 0, target_z_m): the tray floor's centre

    def check(self):
        out = []
        if not (0 < self.fov_y_deg < 180):
            out.append(("camera.fov_y_deg", f"must be in (0, 180), got {self.fov_y_deg}"))
        if self.far_m <= self.near_m:
            out.append(("camera.far_m", f"must exceed camera.near_m, got {self.far_m}"))
        check_range(self.radius_m, "camera.radius_m", out, lo=1e-3)
        check_range(self.polar_deg, "camera.polar_deg", out, lo=0.0, hi=90.0)
        if not (0 <= self.dropout < 1):
            out.append(("camera.dropout", f"must be in [0, 1), got {self.dropout}"))
        return out


@dataclass
class ExecutorConfig:
    name: str = "process"  # serial | process | ray
    workers: int = 0  # 0: one per CPU core
    address: Optional[str] = None  # ray: cluster address; default RAY_ADDRESS or a local instance
    max_in_flight: int = 0  # 0: 2 x workers
    retries: int = 2  # re-runs of a unit whose worker died or that raised
    # a unit running longer than this is stopped (its worker process killed and replaced),
    # recorded as failed (UnitTimeout) and not retried; the stage goes on (0: no limit;
    # process and ray executors; serial runs in the driver and cannot be stopped)
    unit_timeout_s: float = bounded(0.0, ge=0)
    num_cpus_per_unit: float = bounded(1.0, gt=0)
    num_gpus_per_unit: float = bounded(0.0, ge=0)  # ray: GPUs per unit (e.g. 0.25 for scenes fusion/rendering on GPU nodes)
    memory_per_unit_mb: int = 0  # ray: memory resource per unit (0: unset)
    # refuse at start-up a config whose largest buffers of one unit (volume, depth images) are
    # estimated above this (0: no cap); the estimate is in the error message
    max_unit_memory_mb: int = 8192
    lock_wait_s: float = bounded(0.0, ge=0)  # another run writing the same output folder: wait this long, then fail
    # a temporary of another host (whose writer cannot be checked from here) is swept only once
    # untouched this long (0: never); this host's go as soon as their writer's pid is dead
    foreign_tmp_age_s: float = bounded(86400.0, ge=0)

    def check(self):
        out = []
        if self.name not in ("serial", "process", "ray"):
            out.append(("executor", f"unknown executor {self.name!r}; choose serial, process or ray"))
        if self.workers < 0:
            out.append(("executor.workers", f"must be >= 0, got {self.workers}"))
        if self.workers > MAX_WORKERS:
            out.append(("executor.workers", f"must be <= {MAX_WORKERS}, got {self.workers}"))
        if self.max_unit_memory_mb < 0:
            out.append(("executor.max_unit_memory_mb", f"must be >= 0, got {self.max_unit_memory_mb}"))
        if self.max_in_flight < 0:
            out.append(("executor.max_in_flight", f"must be >= 0, got {self.max_in_flight}"))
        if self.retries < 0:
            out.append(("executor.retries", f"must be >= 0, got {self.retries}"))
        return out


@dataclass
class ScenesConfig:
    num_scenes: int = bounded(4, ge=1)
    scenes_per_shard: int = bounded(2, ge=1)
    object_counts: List[int] = field(default_factory=lambda: [5, 10, 15, 20])
    drop_height_m: List[float] = field(default_factory=lambda: [0.37, 0.40])
    # centre of the drop region relative to the tray centre (x, y); objects landing outside the
    # tray are removed, so an offset past the walls empties the scene
    drop_offset_m: List[float] = field(default_factory=lambda: [0.0, 0.0])
    settle_s: float = bounded(1.5, gt=0)
    tray_size_m: List[float] = field(default_factory=lambda: [0.384, 0.384])
    store_depth: bool = False
    observed_tsdf_max: float = 0.5  # |tsdf| (truncation units) at both contacts to call them observed
    repaired_per_object: int = 8  # re-paired negatives per object and scene
    # settling: stop early once every object is slower than these (checked after settle_min_s)
    settle_min_s: float = bounded(0.4, ge=0)
    rest_speed_m_s: float = bounded(0.01, gt=0)
    rest_speed_rad_s: float = bounded(0.1, gt=0)
    timestep_s: float = bounded(0.002, gt=0)  # drop simulation step
    # re-paired negatives: the new pair must be clearly non-antipodal and turn the grasp axis
    repaired_antipodal_max: float = 0.5  # |cos a1| * |cos a2| below this
    repaired_min_angle_deg: float = 30.0
    # check the approach angles of negative pairs too (kinds 1, 3); else their approach_free is
    # all False (they are negatives whatever the scene check says), 2-3x fewer hand poses
    check_negatives: bool = False
    compression: str = "gzip"  # shard datasets: gzip (any HDF5 reader) | lzf (h5py only, faster)
    compression_level: int = 1  # gzip level 1..9 (volumes are large: 1 is 3-4x faster than 4)
    preview_scenes: int = bounded(1, ge=1)  # stage=preview: scenes drawn (from the first shard on)

    def check(self):
        out = []
        if not self.object_counts or any(c < 1 for c in self.object_counts):
            out.append(("scenes.object_counts", f"must be counts >= 1, got {list(self.object_counts)!r}"))
        check_range(self.drop_height_m, "scenes.drop_height_m", out, lo=0.0)
        if not (0 < self.observed_tsdf_max <= 1):
            out.append(("scenes.observed_tsdf_max", f"must be in (0, 1], got {self.observed_tsdf_max}"))
        if len(self.drop_offset_m) != 2:
            out.append(("scenes.drop_offset_m", f"must have 2 values (x, y), got {list(self.drop_offset_m)!r}"))
        if len(self.tray_size_m) != 2:
            out.append(("scenes.tray_size_m", f"must have 2 values (x, y), got {list(self.tray_size_m)!r}"))
        for i, v in enumerate(self.tray_size_m):
            check_positive(v, f"scenes.tray_size_m[{i}]", out)
        if self.repaired_per_object < 0:
            out.append(("scenes.repaired_per_object", f"must be >= 0, got {self.repaired_per_object}"))
        if not (0 < self.repaired_antipodal_max <= 1):
            out.append(("scenes.repaired_antipodal_max", f"must be in (0, 1], got {self.repaired_antipodal_max}"))
        if not (0 <= self.repaired_min_angle_deg <= 90):
            out.append(("scenes.repaired_min_angle_deg", f"must be in [0, 90], got {self.repaired_min_angle_deg}"))
        if self.compression not in ("gzip", "lzf"):
            out.append(("scenes.compression", f"must be gzip or lzf, got {self.compression!r}"))
        if not (1 <= self.compression_level <= 9):
            out.append(("scenes.compression_level", f"must be in 1..9, got {self.compression_level}"))
        return out


# --- export (stage=export) -------------------------------------------------------------------
EXPORT_FORMATS = ("acronym", "scenes", "vgn")


@dataclass
class ExportConfig:
    # ACRONYM: add negatives the analysis decides (colliding and non-antipodal candidates, else
    # simulated grasps pushed into the object), each grasp with a label_source flag, so every
    # object with a simulated success has both classes
    analysis_negatives: bool = True
    analysis_negatives_max: int = bounded(256, ge=0)  # per object, and at most as many as its simulated grasps
    categories: Optional[str] = None  # JSON {object id or fnmatch pattern: Category}; default: from the set
    min_grasps: int = bounded(8, gt=0)  # verify: an object with this many grasps must have both classes

    def check(self):
        out = []
        return out


# --- VGN's data recipe (stage=vgndata) -----------------------------------------------------
@dataclass
class VGNDataConfig:
    """VGN's own data generation in our scenes (:mod:`datagen.vgnrecipe`); VGN's values by default."""

    num_scenes: int = bounded(4, ge=1)  # scenes (one work unit each)
    object_count_lambda: float = bounded(4.0, ge=0)  # objects per scene: Poisson(lambda) + 1
    max_views: int = bounded(6, ge=1)  # depth images per scene: 1 + randint(max_views)
    grasps_per_scene: int = bounded(120, ge=1)  # grasp points per scene
    rotations: int = bounded(6, ge=1)  # yaws per point: linspace(0, pi, rotations)
    # 2: unit-length frame axes (VGN's Rotation.from_matrix); 1: the sets made before, whose
    # tilted frames were sheared (hashed as before, so such a set is recognised, never extended)
    recipe_version: int = 2

    def check(self):
        if self.recipe_version != 2:
            return [
                (
                    "vgndata.recipe_version",
                    f"{self.recipe_version!r}: this code makes version 2 only (version 1 sets were made with "
                    "sheared frames at tilted normals; keep such a set as it is or make a new one)",
                )
            ]
        return []


@dataclass
class Config:
    stage: StageConfig = field(default_factory=StageConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    analyze: AnalyzeConfig = field(default_factory=AnalyzeConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    scenes: ScenesConfig = field(default_factory=ScenesConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    vgndata: VGNDataConfig = field(default_factory=VGNDataConfig)
    out: str = "outputs"  # output root
    seed: int = 0  # global seed; every unit derives its own from it
    data: Optional[str] = None  # train/verify/export: a scenes or labels folder
    format: str = "acronym"  # export format: acronym | scenes
    progress: bool = True  # progress bars
    # train/export/eval: files whose checksum or counts disagree with the dataset's index.json
    # (or manifest): refuse (default) or warn and use them anyway
    data_mismatch: str = "refuse"

    def check(self):
        out = []
        if self.seed < 0:
            out.append(("seed", f"must be >= 0, got {self.seed}"))
        if not self.out:
            out.append(("out", "must be a folder path"))
        if self.format not in EXPORT_FORMATS:
            out.append(("format", f"unknown export format {self.format!r}; available: {list(EXPORT_FORMATS)}"))
        if self.data_mismatch not in ("refuse", "warn"):
            out.append(("data_mismatch", f"must be refuse or warn, got {self.data_mismatch!r}"))
        # every value first: a NaN or a 20-digit count makes the sections' own comparisons
        # meaningless, so those are reported only for values that passed
        generic = value_problems(self)
        if generic:
            return generic
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v):
                out.extend(bound_problems(v, f.name))
                out.extend(v.check())
        out.extend(run_problems(self))
        return out

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        return _dataclass_from_dict(cls, d)

    # Where and how a run executes, not what it makes: never part of a hash, so the same data
    # made on a laptop and on a cluster, or in another folder, has the same config hash.
    RUNTIME_KEYS: ClassVar[tuple] = ("out", "progress", "executor", "stage", "data_mismatch")

    def hash(self, stage: str) -> str:
        """The stage's config hash (:func:`stage_hash`), stored in every file the stage writes."""
        return stage_hash(self, stage)


def _dataclass_from_dict(cls, d: dict):
    """``cls(**d)`` with every field whose default is a dataclass (a section, or a group inside
    one such as ``eval.checkpoints``) rebuilt from its dict the same way."""
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        sub = f.default_factory() if f.default_factory is not MISSING else None
        if is_dataclass(sub) and not isinstance(sub, type) and isinstance(v, dict):
            kwargs[f.name] = _dataclass_from_dict(type(sub), v)
        else:
            kwargs[f.name] = v
    return cls(**kwargs)


# ----------------------------------------------------------------------------- stage hashes
# Config sections whose values shape a stage's outputs (where and how a run executes, progress and
# later stages' sections do not). Keys that only add units (a larger set, more scenes) are left
# out. One table for both the hash written into a stage's files and the resume check, so a
# config the resume check accepts as the same writes the same hash.
OUTPUT_SECTIONS = {
    "meshes": ("seed", "objects"),
    "analyze": ("seed", "objects", "gripper", "analyze"),
    "label": ("seed", "objects", "gripper", "analyze", "label"),
    "scenes": ("seed", "objects", "gripper", "analyze", "label", "volume", "camera", "scenes"),
    "train": ("seed", "objects", "gripper", "analyze", "label", "volume", "camera", "scenes", "train"),
    "eval": ("seed", "objects", "gripper", "volume", "camera", "scenes", "eval"),
    "export": ("seed", "objects", "gripper", "analyze", "label", "export", "format"),
    "verify": ("seed", "export"),  # its reports depend on the files it reads, made afresh each run
    "vgndata": ("seed", "objects", "gripper", "camera", "scenes", "eval", "vgndata"),
}
ADDS_UNITS_ONLY = {
    "objects.count",
    "objects.primitives",
    "scenes.num_scenes",
    "eval.rounds",
    "eval.checkpoint",
    "eval.scenes",
    "eval.methods",
    "eval.protocols",
    "eval.allow_seen_objects",
    "eval.checkpoints.vgn",
    "eval.checkpoints.vpn",
    "vgndata.num_scenes",
}
# Keys that say only how a run executes, never what it makes: left out of every stage hash (the
# execution keys older than this table, such as train.threads, stay in it so the hashes of the
# outputs made before keep their values).
EXECUTION_ONLY = {
    "train.save_minutes",  # how often an epoch in progress is saved; the weights are the same
}
_FRANKA_DESCRIPTION = {
    "kinematics": "slide",
    "linkage": [],
    "assets": "franka_hand",
    "export_name": "panda",
    "path": "",
    **{f"sim.{k}": v for k, v in asdict(GripperSimConfig()).items()},
}
# Keys added after outputs were made without them, each with the value that behaves as those
# outputs did: at that value a key is left out of the stage hash, so the outputs made before it
# keep their hash (and resume) and a config that never names it hashes as before.
HASH_OMITTED_AT = {
    "eval.scene": "tray",
    "eval.cgn_views": "all",
    "eval.cgn_min_score": 0.5,
    "eval.ceiling": True,
    "eval.on_no_grasp": "stop",
    "eval.push_m": 0.04,
    "eval.push_from": "side",
    "eval.push_skip_unmoved": False,
    "eval.unobserved": "occupied",
    "eval.unobserved_margin_m": 0.02,
    # the labelling rule before the cost rules (labeling/schedule.py): every trial run in full,
    # the second pad model on every pair; at these values a config hashes as before, so outputs
    # made under that rule resume with label.early_stop=false label.sequential=off
    # label.compare_sample=all (the new defaults are another rule, and hash as one)
    "label.early_stop": False,
    "label.sequential": "off",
    "label.compare_sample": "all",
    "label.early_stop_check_s": 0.05,
    "label.audit_margin": 0.02,
    "label.audit_confidence": 0.95,
    "label.audit_flip_rate": 0.5,
    # every training scene (train.max_scenes: nested subsets for a learning curve)
    "train.max_scenes": 0,
    # the CPN's and VPN's trainings run their train.epochs (no stop on a stalled validation AP)
    "train.stop_when_stalled": False,
    # VGN's recipe data before its frames were normalised (datagen/vgnrecipe.py base_frames)
    "vgndata.recipe_version": 1,
    # the gripper description's keys added with the second gripper (issue 32): at the Franka's
    # values a config hashes as before
    **{f"gripper.{k}": v for k, v in _FRANKA_DESCRIPTION.items()},
}


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def stage_values(stage: str, d: dict) -> dict:
    """``{dotted key: value}`` of a config dict that shape ``stage``'s outputs (a stage not in
    :data:`OUTPUT_SECTIONS`: every section but the runtime keys)."""
    sections = OUTPUT_SECTIONS.get(stage)
    flat = _flatten({k: v for k, v in d.items() if k not in Config.RUNTIME_KEYS})
    return {
        k: v
        for k, v in flat.items()
        if (sections is None or k.split(".")[0] in sections)
        and k not in ADDS_UNITS_ONLY
        and k not in EXECUTION_ONLY
        and not (k in HASH_OMITTED_AT and v == HASH_OMITTED_AT[k])
    }


def stage_hash_of(stage: str, d: dict) -> str:
    """16 hex digits over the values of a config dict that shape ``stage``'s outputs."""
    return config_hash(stage_values(stage, d))


def stage_hash(cfg: Config, stage: str) -> str:
    """The hash written into every file ``stage`` writes and compared by the resume check."""
    return stage_hash_of(stage, cfg.to_dict())


# ----------------------------------------------------------------------------- generic checks
# One pass over every field of every section, so a field added to any section is covered too:
# floats finite and of sane magnitude, counts bounded, names that become folders plain.
MAX_ABS_FLOAT = 1e9
MAX_COUNT = 10**8  # any int field (seed aside)
MAX_UNITS = 10**6  # work units one stage may list
MAX_WORKERS = 4096
INT_LIMITS = {"seed": 2**63 - 1, "objects.count": MAX_UNITS, "objects.primitives": MAX_UNITS}
PLAIN_NAMES = ("objects.name", "eval.name", "train.name")  # each becomes one folder under out=
_PLAIN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def _values(obj, prefix=""):
    """(key, value) of every leaf of a config (lists give ``key[i]``)."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if is_dataclass(v):
            yield from _values(v, key + ".")
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                yield f"{key}[{i}]", x
        else:
            yield key, v


def value_problems(cfg) -> list:
    """[(key, message)] for non-finite or huge floats, unbounded counts and non-plain names."""
    out = []
    for key, v in _values(cfg):
        if isinstance(v, bool) or v is None:
            continue
        if isinstance(v, float):
            if not math.isfinite(v):
                out.append((key, f"must be a finite number, got {v!r}"))
            elif abs(v) > MAX_ABS_FLOAT:
                out.append((key, f"must be within +-{MAX_ABS_FLOAT:g}, got {v!r}"))
        elif isinstance(v, int):
            limit = INT_LIMITS.get(key.split("[")[0], MAX_COUNT)
            if abs(v) > limit:
                out.append((key, f"must be <= {limit}, got {v}"))
    for key in PLAIN_NAMES:
        section, name = key.split(".")
        v = getattr(getattr(cfg, section), name)
        if not isinstance(v, str) or not _PLAIN.match(v) or v in (".", ".."):
            out.append((key, f"must be a plain folder name (letters, digits, _ . -), got {v!r}"))
    return out


def _fuses_scenes(cfg) -> bool:
    return cfg.stage.name == "scenes" or (cfg.stage.name == "pipeline" and "scenes" in cfg.stage.steps)


def memory_estimate(cfg) -> dict:
    """Bytes of the largest buffers one unit holds: the TSDF volume (float32 tsdf + weight while
    fusing, 8 B a voxel; up to 12 float32 temporaries a voxel when fused in one pass on a GPU,
    48 B; float16 + uint8 per kept volume, 3 B) and the depth images (float32 frames with the
    noise model's temporaries, 16 B a pixel)."""
    voxels = 1
    for n in cfg.volume.shape:
        voxels *= max(int(n), 1)
    kept = max(len(cfg.volume.keep_after), 1)
    frames = max(int(cfg.camera.frames), int(cfg.eval.frames))
    return {"volume": voxels * (8 + 48 + 3 * kept), "images": frames * int(cfg.camera.width) * int(cfg.camera.height) * 16}


def run_problems(cfg) -> list:
    """Checks across sections: frame counts, units per stage, the memory of one unit."""
    out = []
    if _fuses_scenes(cfg):
        beyond = [k for k in cfg.volume.keep_after if k > cfg.camera.frames]
        if beyond:
            out.append(
                (
                    "volume.keep_after",
                    f"counts {beyond} exceed camera.frames={cfg.camera.frames} "
                    f"(a volume cannot be kept after frames never fused)",
                )
            )
    if cfg.scenes.scenes_per_shard >= 1 and math.ceil(cfg.scenes.num_scenes / cfg.scenes.scenes_per_shard) > MAX_UNITS:
        out.append(("scenes.num_scenes", f"gives more than {MAX_UNITS} shards; raise scenes.scenes_per_shard"))
    cap = cfg.executor.max_unit_memory_mb
    if cap and cfg.volume.voxel_size_m > 0 and all(s > 0 for s in cfg.volume.size_m):
        est = memory_estimate(cfg)
        for what, key in (("volume", "volume.voxel_size_m"), ("images", "camera.width")):
            mb = est[what] / 2**20
            if mb > cap:
                detail = (
                    f"{cfg.volume.shape} voxels"
                    if what == "volume"
                    else f"{max(cfg.camera.frames, cfg.eval.frames)} frames of {cfg.camera.width}x{cfg.camera.height}"
                )
                out.append(
                    (key, f"one unit's {what} ({detail}) needs about {mb:,.0f} MB, above executor.max_unit_memory_mb={cap}")
                )
    return out


def config_hash(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def validate(cfg: Config) -> Config:
    problems = cfg.check()
    if problems:
        key, msg = problems[0]
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise ConfigError(f"{key}: {msg}{more}")
    cfg.gripper.resolve()
    return cfg


SCHEMAS = {
    "stage": StageConfig,
    "objects": ObjectsConfig,
    "gripper": GripperConfig,
    "volume": VolumeConfig,
    "camera": CameraConfig,
    "executor": ExecutorConfig,
    "eval": EvalConfig,
}

# Group options a stage uses when the command line names none: the eval runs on held-out
# objects (the procedural set), never on the demo set the shipped checkpoint was trained on.
STAGE_DEFAULT_OPTIONS = {"eval": {"objects": "procedural"}}


def stage_default_overrides(overrides: list[str]) -> list[str]:
    """``overrides`` with the stage's default group options (:data:`STAGE_DEFAULT_OPTIONS`)
    put first where the command line does not choose that group itself."""
    stage = next((o.split("=", 1)[1] for o in overrides if o.startswith("stage=")), "")
    extra = [
        f"{g}={opt}"
        for g, opt in STAGE_DEFAULT_OPTIONS.get(stage, {}).items()
        if not any(o.split("=", 1)[0].lstrip("+~") == g for o in overrides)
    ]
    return extra + list(overrides)


def register_configs() -> None:
    """Register the schemas in Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    for group, schema in SCHEMAS.items():
        cs.store(group=group, name="schema", node=schema)
