"""Configuration schema: one dataclass per Hydra group, registered in the ConfigStore.

The YAML files in ``conf/`` extend these schemas. ``validate(cfg)`` checks every value at
start-up and raises :class:`ConfigError` naming the key, before any work is done.
Each section's ``check()`` returns ``[(key, message), ...]`` for its own fields.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any, ClassVar, List, Optional

STAGES = ["pipeline", "meshes", "analyze", "label", "scenes", "preview", "train", "eval", "verify", "export"]
GROUPS = ["stage", "objects", "gripper", "volume", "camera", "executor", "eval", "recipe"]


class ConfigError(ValueError):
    """A configuration value is invalid. The message names the key."""


def _pos(v, key, out, allow_zero=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)) or v < 0 or (v == 0 and not allow_zero):
        out.append((key, f"must be {'>= 0' if allow_zero else '> 0'}, got {v!r}"))


def _range(lo_hi, key, out, lo=-math.inf, hi=math.inf):
    if len(lo_hi) != 2 or not (lo <= lo_hi[0] <= lo_hi[1] <= hi):
        out.append((key, f"must be [min, max] with {lo} <= min <= max <= {hi}, got {list(lo_hi)!r}"))


def bounded(default: Any = MISSING, *, gt=None, ge=None, le=None) -> Any:
    """A field whose value one generic check (:func:`bound_problems`) keeps within bounds:
    ``gt`` (exclusive) or ``ge`` (inclusive) below, ``le`` above."""
    bounds = {k: b for k, b in (("gt", gt), ("ge", ge), ("le", le)) if b is not None}
    return field(default=default, metadata={"bounds": bounds})


def _bound_text(b: dict) -> str:
    if "ge" in b and "le" in b:
        return f"in [{b['ge']}, {b['le']}]"
    parts = [f"> {b['gt']}"] if "gt" in b else [f">= {b['ge']}"] if "ge" in b else []
    return " and ".join(parts + ([f"<= {b['le']}"] if "le" in b else []))


def bound_problems(section, prefix: str) -> list:
    """[(key, "must be ..., got v")] for the fields of a section declared with :func:`bounded`."""
    out = []
    for f in fields(section):
        b = f.metadata.get("bounds")
        if not b:
            continue
        v = getattr(section, f.name)
        number = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not number or ("gt" in b and v <= b["gt"]) or ("ge" in b and v < b["ge"]) or ("le" in b and v > b["le"]):
            out.append((f"{prefix}.{f.name}", f"must be {_bound_text(b)}, got {v!r}"))
    return out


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


@dataclass
class ObjectsConfig:
    name: str = "demo"                     # set name: out/meshes/<name>
    kind: str = "primitive"                # primitive | procedural | folder
    count: int = bounded(6, ge=1)
    path: Optional[str] = None             # folder kind: where the user's meshes are
    scale: float = bounded(1.0, gt=0)                     # folder kind: factor applied to every mesh
    target_size_m: Optional[float] = None  # folder kind: rescale so the largest extent is this
    density_kg_m3: float = bounded(400.0, gt=0)
    min_size_m: float = bounded(0.01, gt=0)               # reject meshes smaller than this (largest extent)
    max_size_m: float = 0.5                # and larger than this
    target_edge_m: float = bounded(0.004, gt=0)           # vertex density for contact sampling
    coacd_threshold: float = bounded(0.08, gt=0)          # CoACD concavity threshold (lower = more hulls)
    coacd_max_hulls: int = bounded(16, ge=1)
    coacd_mcts_iterations: int = bounded(60, ge=1)
    coacd_preprocess_resolution: int = bounded(50, ge=1)  # CoACD manifold pre-processing voxel resolution
    coacd_resolution: int = bounded(2000, ge=1)           # CoACD surface samples per concavity evaluation
    coacd_cache: bool = True               # reuse decompositions by content hash (false: always recompute)
    cache_dir: Optional[str] = None        # CoACD cache; default <out>/cache/coacd
    # collision hulls: auto (convex -> own hull, built shapes -> their convex parts, other meshes
    # -> CoACD) | coacd (CoACD for every non-convex mesh) | convex (one convex hull each)
    hulls: str = "auto"
    # imported meshes that are not closed solids: convert (point-cloud-utils' Manifold conversion,
    # then measured) | repair (fill small holes only) | reject (only meshes closed as given)
    watertight: str = "convert"
    convert_resolution: int = 5000         # conversion octree leaves (faces and time grow with it)
    convert_tries: int = bounded(2, ge=1)                 # a result off by more than convert_max_shift is redone at 4x resolution
    convert_max_shift: float = bounded(0.05, gt=0)        # refuse a conversion moving the surface > this share of the size
    wall_thickness_m: float = bounded(0.002, gt=0)        # wall given to open shells (a bottle's, a mug's inside)
    max_faces: int = 200000                # denser meshes are decimated to this before anything else

    def check(self):
        out = []
        if self.kind not in ("primitive", "procedural", "folder"):
            out.append(("objects.kind", f"unknown kind {self.kind!r}; choose primitive, procedural or folder"))
        if self.kind == "folder" and not self.path:
            out.append(("objects.path", "objects=folder needs objects.path=DIR"))
        if self.target_size_m is not None:
            _pos(self.target_size_m, "objects.target_size_m", out)
        if self.max_size_m <= self.min_size_m:
            out.append(("objects.max_size_m", f"must exceed objects.min_size_m ({self.min_size_m}), got {self.max_size_m}"))
        if self.hulls not in ("auto", "coacd", "convex"):
            out.append(("objects.hulls", f"must be auto, coacd or convex, got {self.hulls!r}"))
        if self.watertight not in ("convert", "repair", "reject"):
            out.append(("objects.watertight", f"must be convert, repair or reject, got {self.watertight!r}"))
        if self.convert_resolution < 100:
            out.append(("objects.convert_resolution", f"must be >= 100, got {self.convert_resolution}"))
        if self.max_faces < 1000:
            out.append(("objects.max_faces", f"must be >= 1000, got {self.max_faces}"))
        return out


@dataclass
class GripperConfig:
    name: str = "franka"
    max_opening_m: float = bounded(0.08, gt=0)
    finger_travel_m: float = bounded(0.04, gt=0)
    finger_base_z_m: float = 0.0584
    fingertip_depth_m: float = bounded(0.1034, gt=0)
    clearance_m: float = bounded(0.005, ge=0)        # fingers open to width + 2 * clearance (capped at max)
    grip_force_n: float = bounded(70.0, gt=0)        # total closing force of both fingers

    def check(self):
        out = []
        if self.name != "franka":
            out.append(("gripper.name", f"unknown gripper {self.name!r}; available: ['franka']"))
        return out

    def model(self):
        from datagen.gripper import get_gripper

        return get_gripper(self.name, max_opening_m=self.max_opening_m, finger_travel_m=self.finger_travel_m,
                           finger_base_z_m=self.finger_base_z_m, fingertip_depth_m=self.fingertip_depth_m)


@dataclass
class VolumeConfig:
    name: str = "default"
    size_m: List[float] = field(default_factory=lambda: [0.384, 0.384, 0.288])  # x, y, z above the tray floor
    voxel_size_m: float = bounded(0.006, gt=0)
    truncation_m: float = bounded(0.018, gt=0)
    keep_after: List[int] = field(default_factory=lambda: [6, 11, 15, 20])     # frames fused per kept volume
    device: str = "auto"                 # auto | cpu | cuda
    # voxel layers below the tray floor (origin z = -floor_voxels * voxel_size_m), so the floor's
    # zero crossing lies between voxel centres and is part of the fused surface
    floor_voxels: int = 2
    slab_voxels: int = bounded(8, ge=1)                 # CPU fusion works on x-slabs this thick (cache-sized)

    @property
    def shape(self) -> tuple:
        return tuple(int(round(s / self.voxel_size_m)) for s in self.size_m)

    def check(self):
        out = []
        if len(self.size_m) != 3:
            out.append(("volume.size_m", f"must have 3 values, got {list(self.size_m)!r}"))
        for i, s in enumerate(self.size_m):
            _pos(s, f"volume.size_m[{i}]", out)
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
    noise: bool = True                   # Kinect-style axial/lateral noise and dropout
    noise_axial_m: float = bounded(0.0012, ge=0)        # at 1 m; grows quadratically with depth
    noise_lateral_px: float = bounded(0.5, ge=0)
    dropout: float = 0.01
    target_z_m: float = 0.0              # cameras look at (0, 0, target_z_m): the tray floor's centre

    def check(self):
        out = []
        if not (0 < self.fov_y_deg < 180):
            out.append(("camera.fov_y_deg", f"must be in (0, 180), got {self.fov_y_deg}"))
        if self.far_m <= self.near_m:
            out.append(("camera.far_m", f"must exceed camera.near_m, got {self.far_m}"))
        _range(self.radius_m, "camera.radius_m", out, lo=1e-3)
        _range(self.polar_deg, "camera.polar_deg", out, lo=0.0, hi=90.0)
        if not (0 <= self.dropout < 1):
            out.append(("camera.dropout", f"must be in [0, 1), got {self.dropout}"))
        return out


@dataclass
class ExecutorConfig:
    name: str = "process"                # serial | process | ray
    workers: int = 0                     # 0: one per CPU core
    address: Optional[str] = None        # ray: cluster address; default RAY_ADDRESS or a local instance
    max_in_flight: int = 0               # 0: 2 x workers
    retries: int = 2                     # re-runs of a unit whose worker died or that raised
    num_cpus_per_unit: float = bounded(1.0, gt=0)
    num_gpus_per_unit: float = bounded(0.0, ge=0)      # ray: GPUs per unit (e.g. 0.25 for scenes fusion/rendering on GPU nodes)
    memory_per_unit_mb: int = 0          # ray: memory resource per unit (0: unset)
    # refuse at start-up a config whose largest buffers of one unit (volume, depth images) are
    # estimated above this (0: no cap); the estimate is in the error message
    max_unit_memory_mb: int = 8192
    lock_wait_s: float = bounded(0.0, ge=0)             # another run writing the same output folder: wait this long, then fail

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
class AnalyzeConfig:
    contacts: int = bounded(2000, ge=1)                 # surface contacts sampled per object
    sampling: str = "area"               # area | vertices
    min_width_m: float = bounded(0.002, ge=0)
    antipodal_threshold: float = 0.93    # s >= threshold passes analytically
    approach_angles: int = bounded(64, ge=1)            # over 2 pi about the grasp axis
    batch_poses: int = bounded(4096, ge=1)              # poses per FCL query round
    collision_geometry: str = "mesh"     # mesh (visual mesh, FCL triangle soup) | hulls (convex hulls, solids)
    cover_spacing_m: float = bounded(0.004, gt=0)       # collision pre-filter point spacing: speed only, never the result
    # friction-cone sampler: contacts matched along a direction inside a cone around -n
    # (half-angle 45 deg: the friction cone of mu = 1, the top of label.friction_range, so the
    # pairs span held and slipping grasps at every friction the trials draw)
    cone_contacts: int = 1000
    cone_half_angle_deg: float = 45.0

    def check(self):
        out = []
        if self.cone_contacts < 0:
            out.append(("analyze.cone_contacts", f"must be >= 0, got {self.cone_contacts}"))
        if not (0 <= self.cone_half_angle_deg < 90):
            out.append(("analyze.cone_half_angle_deg", f"must be in [0, 90), got {self.cone_half_angle_deg}"))
        if self.collision_geometry not in ("mesh", "hulls"):
            out.append(("analyze.collision_geometry", f"must be mesh or hulls, got {self.collision_geometry!r}"))
        if self.sampling not in ("area", "vertices"):
            out.append(("analyze.sampling", f"must be area or vertices, got {self.sampling!r}"))
        if not (0 < self.antipodal_threshold <= 1):
            out.append(("analyze.antipodal_threshold", f"must be in (0, 1], got {self.antipodal_threshold}"))
        return out


@dataclass
class LabelConfig:
    # Trial budget (the embedded demo, 6 objects, labels in well under a minute on 2 cores;
    # a full set is a cluster job: the stage prints the trials and core-hours it implies).
    pairs_per_object: int = bounded(48, ge=1)           # pairs drawn per object (farthest-point spread in each stratum)
    angles_per_pair: int = bounded(4, ge=1)             # collision-free approach angles tried per pair
    # budget shares of the strata: analytic passes, near misses, pairs well below the threshold,
    # friction-cone sampler pairs (labeling.physics.strata); unused shares go to the others
    stratum_fractions: List[float] = field(default_factory=lambda: [0.25, 0.25, 0.2, 0.3])
    near_miss_min_antipodal: float = bounded(0.6, ge=0, le=1) # lowest antipodal score of a near miss
    trials: int = bounded(4, ge=1)                      # K trials per (pair, angle): 1 nominal + K-1 perturbed
    quality_threshold: float = bounded(0.5, ge=0, le=1)       # label = success fraction >= threshold
    # Simulator (labeling/physics.py; checked against a 1 ms reference by tests and benchmark)
    timestep_s: float = bounded(0.002, gt=0)
    solver: str = "Newton"               # Newton | CG | PGS
    solver_iterations: int = bounded(20, ge=1)          # cap; Newton converges in ~1.5 iterations here
    ls_iterations: int = bounded(50, ge=1)              # line-search cap; fewer lets the solve diverge at contact
    impratio: float = bounded(10.0, gt=0)               # friction-to-normal impedance ratio (elliptic cones)
    # Motion of one trial (VGN's approach/close/lift plus a shake)
    approach_m: float = bounded(0.05, ge=0)
    approach_s: float = bounded(0.25, gt=0)
    close_s: float = bounded(0.5, gt=0)
    lift_m: float = bounded(0.10, ge=0)
    lift_s: float = bounded(0.4, gt=0)
    shake_s: float = bounded(0.5, ge=0)
    shake_amplitude_m: float = bounded(0.03, ge=0)      # circle radius in the vertical plane: peak 3 g at 5 Hz
    shake_amplitude_deg: float = bounded(10.0, ge=0)    # wobble about the hand's x and y axes
    shake_hz: float = bounded(5.0, ge=0)
    support: str = "touch"               # the object's weight acts from: touch (fingers reach it) | lift
    # Contact model of the pads (patch: several points over the pad, point: one per pad) and
    # the model every candidate is also run under, to flag model-sensitive labels (none: skip)
    contact_model: str = "patch"
    compare_contact_model: str = "point"
    # The world varies between trials 1..K-1 (trial 0 is nominal); ranges and their sources
    # in docs/dataset-format.md (labels)
    jitter_m: float = bounded(0.003, ge=0)              # translation, uniform in a ball of this radius
    jitter_deg: float = bounded(3.0, ge=0)              # rotation about a uniform axis, angle uniform in [0, this]
    friction_range: List[float] = field(default_factory=lambda: [0.2, 1.0])    # sliding friction, uniform
    density_range: List[float] = field(default_factory=lambda: [150.0, 1100.0])  # kg/m^3, log-uniform
    com_offset_fraction: float = bounded(0.2, ge=0, le=1)     # COM offset per axis, uniform in +- this x half extent
    # Success criterion at the end of the shake
    min_finger_gap_m: float = bounded(0.002, ge=0)      # fingers closed further than this: object lost
    max_slip_m: float = bounded(0.02, ge=0)             # object box corners moved less than this in the hand frame
    max_turn_deg: float = bounded(15.0, ge=0)           # the grasp axis turned less than this in the hand while closing
    threads: int = bounded(1, ge=1)                     # rollout threads per unit (units already run one per core)

    def check(self):
        out = []                         # bounds of single values: bounded() fields
        if self.trials > 255:
            out.append(("label.trials", f"must be <= 255 (stored as uint8 counts), got {self.trials}"))
        if self.solver not in ("Newton", "CG", "PGS"):
            out.append(("label.solver", f"must be Newton, CG or PGS, got {self.solver!r}"))
        fr = list(self.stratum_fractions)
        if len(fr) != 4 or any(not (0 <= x <= 1) for x in fr) or sum(fr) <= 0:
            out.append(("label.stratum_fractions", f"must be 4 shares in [0, 1] (analytic, near_miss, below, "
                                                   f"cone) with a positive sum, got {fr}"))
        if self.support not in ("touch", "lift"):
            out.append(("label.support", f"must be touch or lift, got {self.support!r}"))
        if self.contact_model not in ("patch", "point"):
            out.append(("label.contact_model", f"must be patch or point, got {self.contact_model!r}"))
        if self.compare_contact_model not in ("patch", "point", "none"):
            out.append(("label.compare_contact_model",
                        f"must be patch, point or none, got {self.compare_contact_model!r}"))
        if self.timestep_s > 0.005:
            out.append(("label.timestep_s", f"must be <= 0.005 (the contact and weld time constants, "
                                            f"0.01 s, need 2 steps), got {self.timestep_s}"))
        _range(self.friction_range, "label.friction_range", out, lo=0.0)
        _range(self.density_range, "label.density_range", out, lo=1.0)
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
    observed_tsdf_max: float = 0.5       # |tsdf| (truncation units) at both contacts to call them observed
    repaired_per_object: int = 8         # re-paired negatives per object and scene
    # settling: stop early once every object is slower than these (checked after settle_min_s)
    settle_min_s: float = bounded(0.4, ge=0)
    rest_speed_m_s: float = bounded(0.01, gt=0)
    rest_speed_rad_s: float = bounded(0.1, gt=0)
    timestep_s: float = bounded(0.002, gt=0)            # drop simulation step
    # re-paired negatives: the new pair must be clearly non-antipodal and turn the grasp axis
    repaired_antipodal_max: float = 0.5  # |cos a1| * |cos a2| below this
    repaired_min_angle_deg: float = 30.0
    # check the approach angles of negative pairs too (kinds 1, 3); else their approach_free is
    # all False (they are negatives whatever the scene check says), 2-3x fewer hand poses
    check_negatives: bool = False
    compression: str = "gzip"            # shard datasets: gzip (any HDF5 reader) | lzf (h5py only, faster)
    compression_level: int = 1           # gzip level 1..9 (volumes are large: 1 is 3-4x faster than 4)
    preview_scenes: int = bounded(1, ge=1)              # stage=preview: scenes drawn (from the first shard on)

    def check(self):
        out = []
        if not self.object_counts or any(c < 1 for c in self.object_counts):
            out.append(("scenes.object_counts", f"must be counts >= 1, got {list(self.object_counts)!r}"))
        _range(self.drop_height_m, "scenes.drop_height_m", out, lo=0.0)
        if not (0 < self.observed_tsdf_max <= 1):
            out.append(("scenes.observed_tsdf_max", f"must be in (0, 1], got {self.observed_tsdf_max}"))
        if len(self.drop_offset_m) != 2:
            out.append(("scenes.drop_offset_m", f"must have 2 values (x, y), got {list(self.drop_offset_m)!r}"))
        if len(self.tray_size_m) != 2:
            out.append(("scenes.tray_size_m", f"must have 2 values (x, y), got {list(self.tray_size_m)!r}"))
        for i, v in enumerate(self.tray_size_m):
            _pos(v, f"scenes.tray_size_m[{i}]", out)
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


MODEL_KINDS = ("cpn", "vgn", "vpn")     # training/models.py REGISTRY


@dataclass
class TrainConfig:
    name: str = "cpn"                    # run name: out/train/<name>
    epochs: int = bounded(20, ge=1)
    batch_volumes: int = bounded(2, ge=1)               # volumes per optimisation step
    pairs_per_volume: int = bounded(512, ge=1)          # pairs drawn per volume (paper: 512)
    positive_fraction: float = 0.5       # of those, positive (paper: half)
    lr: float = bounded(5e-4, gt=0)                     # Adam (paper: 5e-4)
    weight_decay: float = bounded(0.0, ge=0)
    schedule: str = "cosine"             # cosine | step | constant learning-rate schedule per epoch
    lr_final_fraction: float = 0.05      # cosine: the last epoch's lr as a fraction of lr
    step_epochs: int = 0                 # step: lr x 0.1 every this many epochs (0: a third of the run)
    preset: str = "cpu"                  # U-Net widths: cpu 8-16-32-64-128 | paper 16-32-64-128-256
    channels: List[int] = field(default_factory=list)   # explicit widths per level (overrides preset)
    feature_scales: int = bounded(4, ge=1)              # finest decoder scales sampled at each contact
    head_hidden: List[int] = field(default_factory=lambda: [128, 128])  # pair MLP (paper: 128-128)
    pair_geometry: bool = True           # add symmetric pair geometry (width, normal alignment) to the head
    val_fraction: float = 0.2            # fraction of scenes (never pairs) held out for validation
    class_weighted: bool = False         # BCE weights so both classes of a batch weigh the same
    augment: bool = True                 # flips in x/y and 90-degree rotations about z (train only)
    num_workers: int = 2                 # DataLoader worker processes (0: in the training process)
    device: str = "auto"                 # auto | cpu | cuda
    threads: int = 0                     # torch intra-op CPU threads (0: half the cores, at least 1)
    amp: bool = True                     # mixed precision (CUDA only)
    checkpoint_every: int = bounded(1, ge=1)            # epochs between numbered checkpoints (last.pt every epoch)
    keep_checkpoints: int = 3            # numbered checkpoints kept (0: all)
    max_minutes: float = bounded(0.0, ge=0)             # stop after the epoch that passes this budget (0: no limit)
    resume: bool = True                  # continue from checkpoints/last.pt when it exists
    # --- model kind (training/models.py): one loop and one checkpoint format for all
    model: str = "cpn"                   # cpn | vgn | vpn

    PRESETS: ClassVar[dict] = {"cpu": [8, 16, 32, 64, 128], "paper": [16, 32, 64, 128, 256]}

    def resolved_channels(self) -> List[int]:
        return list(self.channels) if self.channels else list(self.PRESETS.get(self.preset, []))

    def check(self):
        out = []
        if not (0 < self.positive_fraction < 1):
            out.append(("train.positive_fraction", f"must be in (0, 1), got {self.positive_fraction}"))
        if self.schedule not in ("cosine", "step", "constant"):
            out.append(("train.schedule", f"must be cosine, step or constant, got {self.schedule!r}"))
        if not (0 < self.lr_final_fraction <= 1):
            out.append(("train.lr_final_fraction", f"must be in (0, 1], got {self.lr_final_fraction}"))
        if self.step_epochs < 0:
            out.append(("train.step_epochs", f"must be >= 0, got {self.step_epochs}"))
        if not (0 <= self.val_fraction < 1):
            out.append(("train.val_fraction", f"must be in [0, 1), got {self.val_fraction}"))
        if not self.channels and self.preset not in self.PRESETS:
            out.append(("train.preset", f"unknown preset {self.preset!r}; choose one of {sorted(self.PRESETS)}"))
        ch = self.resolved_channels()
        if self.channels and (len(ch) < 2 or any(c < 1 for c in ch)):
            out.append(("train.channels", f"must be >= 2 positive widths, got {list(self.channels)!r}"))
        elif ch and self.feature_scales > len(ch) - 1:
            out.append(("train.feature_scales", f"must be <= {len(ch) - 1} (decoder levels of channels {ch}), "
                                                f"got {self.feature_scales}"))
        if not self.head_hidden or any(h < 1 for h in self.head_hidden):
            out.append(("train.head_hidden", f"must be positive widths, got {list(self.head_hidden)!r}"))
        if self.num_workers < 0:
            out.append(("train.num_workers", f"must be >= 0, got {self.num_workers}"))
        if self.threads < 0:
            out.append(("train.threads", f"must be >= 0, got {self.threads}"))
        if self.device not in ("auto", "cpu", "cuda"):
            out.append(("train.device", f"must be auto, cpu or cuda, got {self.device!r}"))
        if self.keep_checkpoints < 0:
            out.append(("train.keep_checkpoints", f"must be >= 0, got {self.keep_checkpoints}"))
        if self.model not in MODEL_KINDS:
            out.append(("train.model", f"unknown model kind {self.model!r}; choose from {list(MODEL_KINDS)}"))
        return out


EVAL_PROTOCOLS = ("single_grasp", "clutter_removal")
EVAL_METHODS = ("cpn", "vgn", "vpn", "antipodal", "normal")   # training/detector.py METHODS
LEARNED_METHODS = MODEL_KINDS                                    # methods that need a checkpoint


@dataclass
class LearnedCheckpoints:
    """``eval.checkpoints.<method>``: the checkpoint of each learned baseline (the CPN's is
    ``eval.checkpoint``); None: ``checkpoints/<method>-default.pt``, else the best checkpoint of
    ``<out>/train/<method>/``, else the method is skipped with a note."""

    vgn: Optional[str] = None
    vpn: Optional[str] = None


@dataclass
class EvalConfig:
    name: str = "default"
    checkpoint: Optional[str] = None     # default: the shipped checkpoint
    # Protocols (the paper's two tables), on the same seeded scenes for every method:
    # single_grasp (Table 1: one grasp per scene, AS / CFR / GSR over eval.scenes scenes per level),
    # clutter_removal (Table 2: clear the tray, GSR / GCR over eval.rounds rounds per level).
    protocols: List[str] = field(default_factory=lambda: ["single_grasp", "clutter_removal"])
    scenes: int = 3                      # single_grasp: independent scenes per clutter level
    rounds: int = 1                      # clutter_removal: rounds per clutter level (the first scenes)
    object_counts: List[int] = field(default_factory=lambda: [5, 10])
    allow_seen_objects: bool = False     # report on the checkpoint's training objects (marked "seen objects")
    failure_strips: int = 4              # image strips of failed attempts in the report
    methods: List[str] = field(default_factory=lambda: ["cpn", "antipodal", "normal"])
    top_fraction: float = 0.003
    approach_angles: int = bounded(32, ge=1)            # over pi
    cluster_radius_m: float = bounded(0.02, gt=0)
    width_margin_m: float = bounded(0.01, ge=0)
    max_failures: int = bounded(3, ge=1)
    single_shot: bool = True
    # detector (training/detector.py)
    min_width_m: float = bounded(0.004, ge=0)           # pairs narrower than this are ray-march artefacts
    max_contacts: int = 20000            # marching-cubes vertices kept (even stride subsample)
    march_step_voxels: float = bounded(0.5, gt=0)       # ray-march step along -n, in voxels
    batch_pairs: int = 8192              # pairs per scorer call
    min_candidates: int = 64             # top-k floor when the top fraction keeps fewer pairs
    max_candidates: int = 256            # top-k cap on pairs checked for approach collisions
    point_spacing_m: float = bounded(0.006, gt=0)       # gripper surface-point spacing for the TSDF check
    max_grasps: int = 8                  # ranked grasps returned (one per cluster)
    normal_depth_m: float = bounded(0.02, ge=0)         # normal baseline: grasp centre this far inside along -n
    normal_width_m: float = bounded(0.08, gt=0)         # normal baseline: fixed opening width
    normal_points: int = 512             # normal baseline: surface points tried
    # closed loop (training/evaluate.py)
    frames: int = 4                      # depth views per attempt (closed loop and single shot)
    max_attempts: int = 0                # per method and round; 0: 2 x objects + 2
    camera_offset_m: List[float] = field(default_factory=lambda: [0.05, 0.0, 0.0])  # eye-in-hand camera, hand frame
    approach_m: float = bounded(0.08, ge=0)             # pre-grasp stand-off along the approach axis
    lift_m: float = bounded(0.2, ge=0)                  # lift height after closing (the tray walls are 0.06 m)
    move_speed_m_s: float = 0.5          # hand speed between views and to the pre-grasp pose
    turn_speed_rad_s: float = 3.0
    approach_speed_m_s: float = 0.1
    lift_speed_m_s: float = 0.2
    close_s: float = 0.6
    hold_s: float = bounded(0.4, ge=0)
    timestep_s: float = 0.002
    min_finger_gap_m: float = bounded(0.002, ge=0)      # fingers closer than this at the end: nothing held
    strip: bool = True                   # image strip of the first round (strip.png)
    device: str = "auto"                 # CPN: auto | cpu | cuda
    cpn_min_score: float = 0.5           # CPN pairs below this probability are never grasped
    # --- learned baselines (training/models.py): one checkpoint per learned method other than cpn
    checkpoints: LearnedCheckpoints = field(default_factory=lambda: LearnedCheckpoints())
    vgn_min_quality: float = 0.5         # VGN voxels below this quality are never grasped
    vgn_nms_voxels: int = bounded(3, ge=1)             # VGN non-maximum suppression window, voxels per side

    def check(self):
        out = []
        for p in self.protocols:
            if p not in EVAL_PROTOCOLS:
                out.append(("eval.protocols", f"unknown protocol {p!r}; choose from {list(EVAL_PROTOCOLS)}"))
        if not self.protocols:
            out.append(("eval.protocols", "needs at least one protocol"))
        if self.scenes < 0:
            out.append(("eval.scenes", f"must be >= 0, got {self.scenes}"))
        if self.failure_strips < 0:
            out.append(("eval.failure_strips", f"must be >= 0, got {self.failure_strips}"))
        if "single_grasp" in self.protocols and self.scenes < 1:
            out.append(("eval.scenes", "must be >= 1 with the single_grasp protocol"))
        if not (0 <= self.cpn_min_score <= 1):
            out.append(("eval.cpn_min_score", f"must be in [0, 1], got {self.cpn_min_score}"))
        for m in self.methods:
            if m not in EVAL_METHODS:
                out.append(("eval.methods", f"unknown method {m!r}; choose from {list(EVAL_METHODS)}"))
        if not (0 <= self.vgn_min_quality <= 1):
            out.append(("eval.vgn_min_quality", f"must be in [0, 1], got {self.vgn_min_quality}"))
        if not self.methods:
            out.append(("eval.methods", "needs at least one method"))
        if len(self.camera_offset_m) != 3:
            out.append(("eval.camera_offset_m", f"must have 3 values, got {list(self.camera_offset_m)!r}"))
        if self.max_attempts < 0:
            out.append(("eval.max_attempts", f"must be >= 0, got {self.max_attempts}"))
        for k in ("move_speed_m_s", "turn_speed_rad_s", "approach_speed_m_s", "lift_speed_m_s", "timestep_s",
                  "close_s"):
            _pos(getattr(self, k), f"eval.{k}", out)
        if self.device not in ("auto", "cpu", "cuda"):
            out.append(("eval.device", f"must be auto, cpu or cuda, got {self.device!r}"))
        for k in ("frames", "max_contacts", "batch_pairs", "min_candidates", "max_candidates", "max_grasps",
                  "normal_points"):
            if getattr(self, k) < 1:
                out.append((f"eval.{k}", f"must be >= 1, got {getattr(self, k)}"))
        if self.min_candidates > self.max_candidates:
            out.append(("eval.min_candidates", f"must be <= eval.max_candidates ({self.max_candidates}), got {self.min_candidates}"))
        if self.rounds < 0 or ("clutter_removal" in self.protocols and self.rounds < 1):
            out.append(("eval.rounds", f"must be >= 1 with the clutter_removal protocol, got {self.rounds}"))
        if not self.object_counts or any(c < 1 for c in self.object_counts):
            out.append(("eval.object_counts", f"must be counts >= 1, got {list(self.object_counts)!r}"))
        if not (0 < self.top_fraction <= 1):
            out.append(("eval.top_fraction", f"must be in (0, 1], got {self.top_fraction}"))
        return out


# --- export (stage=export) -------------------------------------------------------------------
EXPORT_FORMATS = ("acronym", "scenes", "vgn")


@dataclass
class ExportConfig:
    # ACRONYM: add negatives the analysis decides (colliding and non-antipodal candidates, else
    # simulated grasps pushed into the object), each grasp with a label_source flag, so every
    # object with a simulated success has both classes
    analysis_negatives: bool = True
    analysis_negatives_max: int = bounded(256, ge=0)    # per object, and at most as many as its simulated grasps
    categories: Optional[str] = None     # JSON {object id or fnmatch pattern: Category}; default: from the set
    min_grasps: int = bounded(8, gt=0)                  # verify: an object with this many grasps must have both classes

    def check(self):
        out = []
        return out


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
    out: str = "outputs"                 # output root
    seed: int = 0                        # global seed; every unit derives its own from it
    data: Optional[str] = None           # train/verify/export: a scenes or labels folder
    format: str = "acronym"              # export format: acronym | scenes
    progress: bool = True                # progress bars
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
    def from_dict(cls, d: dict) -> "Config":
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            sub = f.default_factory() if f.default_factory is not MISSING else None
            if is_dataclass(sub) and not isinstance(sub, type) and isinstance(v, dict):
                kwargs[f.name] = type(sub)(**v)
            else:
                kwargs[f.name] = v
        return cls(**kwargs)

    # Where and how a run executes, not what it makes: never part of a hash, so the same data
    # made on a laptop and on a cluster, or in another folder, has the same config hash.
    RUNTIME_KEYS: ClassVar[tuple] = ("out", "progress", "executor", "stage", "data_mismatch")

    def hash(self, stage: str) -> str:
        """The stage's config hash (:func:`stage_hash`), stored in every file the stage writes."""
        return stage_hash(self, stage)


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
    "verify": ("seed", "export"),        # its reports depend on the files it reads, made afresh each run
}
ADDS_UNITS_ONLY = {"objects.count", "scenes.num_scenes", "eval.rounds", "eval.checkpoint", "eval.scenes",
                   "eval.allow_seen_objects", "eval.checkpoints.vgn", "eval.checkpoints.vpn"}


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
    return {k: v for k, v in flat.items()
            if (sections is None or k.split(".")[0] in sections) and k not in ADDS_UNITS_ONLY}


def stage_hash_of(stage: str, d: dict) -> str:
    """16 hex digits over the values of a config dict that shape ``stage``'s outputs."""
    return config_hash(stage_values(stage, d))


def stage_hash(cfg: "Config", stage: str) -> str:
    """The hash written into every file ``stage`` writes and compared by the resume check."""
    return stage_hash_of(stage, cfg.to_dict())


# ----------------------------------------------------------------------------- generic checks
# One pass over every field of every section, so a field added to any section is covered too:
# floats finite and of sane magnitude, counts bounded, names that become folders plain.
MAX_ABS_FLOAT = 1e9
MAX_COUNT = 10**8                        # any int field (seed aside)
MAX_UNITS = 10**6                        # work units one stage may list
MAX_WORKERS = 4096
INT_LIMITS = {"seed": 2**63 - 1, "objects.count": MAX_UNITS}
PLAIN_NAMES = ("objects.name", "eval.name", "train.name")   # each becomes one folder under out=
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
            out.append(("volume.keep_after", f"counts {beyond} exceed camera.frames={cfg.camera.frames} "
                                             f"(a volume cannot be kept after frames never fused)"))
    if cfg.scenes.scenes_per_shard >= 1 and math.ceil(cfg.scenes.num_scenes / cfg.scenes.scenes_per_shard) > MAX_UNITS:
        out.append(("scenes.num_scenes", f"gives more than {MAX_UNITS} shards; raise scenes.scenes_per_shard"))
    cap = cfg.executor.max_unit_memory_mb
    if cap and cfg.volume.voxel_size_m > 0 and all(s > 0 for s in cfg.volume.size_m):
        est = memory_estimate(cfg)
        for what, key in (("volume", "volume.voxel_size_m"), ("images", "camera.width")):
            mb = est[what] / 2**20
            if mb > cap:
                detail = (f"{cfg.volume.shape} voxels" if what == "volume" else
                          f"{max(cfg.camera.frames, cfg.eval.frames)} frames of {cfg.camera.width}x{cfg.camera.height}")
                out.append((key, f"one unit's {what} ({detail}) needs about {mb:,.0f} MB, above "
                                 f"executor.max_unit_memory_mb={cap}"))
    return out


def config_hash(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def validate(cfg: Config) -> Config:
    problems = cfg.check()
    if problems:
        key, msg = problems[0]
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise ConfigError(f"{key}: {msg}{more}")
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
    extra = [f"{g}={opt}" for g, opt in STAGE_DEFAULT_OPTIONS.get(stage, {}).items()
             if not any(o.split("=", 1)[0].lstrip("+~") == g for o in overrides)]
    return extra + list(overrides)


def register_configs() -> None:
    """Register the schemas in Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    for group, schema in SCHEMAS.items():
        cs.store(group=group, name="schema", node=schema)
