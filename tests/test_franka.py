"""The MuJoCo Franka hand (datagen/franka.py): compiles, steps without warnings, matches the
Gripper geometry, squeezes with the configured force, tracks commanded poses."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from datagen import franka, mjcf  # noqa: E402
from datagen import geometry as geo  # noqa: E402
from datagen.gripper import Gripper  # noqa: E402

G = Gripper()


def hand_model(extra_body: str = "", timestep: float = 0.005, visual: bool = False, grip: float = 70.0):
    xml = mjcf.world(
        franka.hand_body(G, visual=visual) + extra_body,
        franka.hand_assets(G, visual=visual),
        timestep=timestep,
        options='solver="Newton" iterations="20" ls_iterations="50" impratio="10"',
        extra=franka.hand_extra(G, grip_force_n=grip),
    )
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def test_hand_uses_the_real_collision_meshes():
    m, _ = hand_model(visual=True)
    import trimesh

    palm = trimesh.load(G.mesh_paths("collision")["hand"], force="mesh")
    finger = trimesh.load(G.mesh_paths("collision")["finger"], force="mesh")
    sizes = {m.mesh(i).name: int(m.mesh_vertnum[i]) for i in range(m.nmesh)}
    assert sizes["hand_palm_c"] == len(palm.vertices)
    assert sizes["hand_finger_c"] == len(finger.vertices)
    collide = [m.geom(i).name for i in range(m.ngeom) if m.geom_contype[i] or m.geom_conaffinity[i]]
    assert sorted(collide) == ["hand_left_pad", "hand_palm", "hand_right_pad"]
    assert all(m.geom(n).type == mujoco.mjtGeom.mjGEOM_MESH for n in collide)


def test_fingers_match_the_gripper_geometry():
    """MuJoCo finger frames at opening w equal T_grasp_hand @ Gripper.finger_transforms(w)."""
    m, d = hand_model()
    for w in (0.0, 0.03, 0.08):
        d.qpos[m.jnt_qposadr[m.joint("hand_left_joint").id]] = w / 2
        d.qpos[m.jnt_qposadr[m.joint("hand_right_joint").id]] = w / 2
        mujoco.mj_kinematics(m, d)
        T_left, T_right = G.finger_transforms(w)
        for name, T_hand_finger in (("hand_left", T_left), ("hand_right", T_right)):
            T = G.T_grasp_hand @ T_hand_finger
            b = m.body(name).id
            np.testing.assert_allclose(d.xpos[b], T[:3, 3], atol=1e-9)
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3), T[:3, :3], atol=1e-9)


def test_compiles_and_steps_one_second_with_noisy_controls_without_warnings():
    m, d = hand_model(visual=True)
    rng = np.random.default_rng(0)
    steps = int(round(1.0 / m.opt.timestep))
    lo, hi = m.actuator_ctrlrange[0]
    for _ in range(steps):
        d.ctrl[0] = rng.uniform(lo, hi)
        d.mocap_pos[0] = d.mocap_pos[0] + rng.normal(scale=0.001, size=3)
        mujoco.mj_step(m, d)
    assert mjcf.warnings(m, d) == []
    assert mjcf.state_finite(d)
    gap = d.qpos[m.jnt_qposadr[m.joint("hand_left_joint").id]] + d.qpos[m.jnt_qposadr[m.joint("hand_right_joint").id]]
    assert -1e-3 <= gap <= G.max_opening_m + 1e-3


@pytest.mark.parametrize("grip", [70.0, 40.0])
def test_squeeze_force_is_the_grip_force(grip):
    """Closing on a fixed 4 cm block: each pad presses with grip/2, the fingers stay coupled."""
    block = '<body name="block" pos="0 0 0"><geom type="box" size="0.01 0.02 0.01"/></body>'
    m, d = hand_model(block, grip=grip)
    jl = m.jnt_qposadr[m.joint("hand_left_joint").id]
    d.qpos[jl : jl + 2] = 0.03
    d.ctrl[0] = franka.CLOSE_CTRL_M
    for _ in range(200):
        mujoco.mj_step(m, d)
    force = {"hand_left_pad": 0.0, "hand_right_pad": 0.0}
    f6 = np.zeros(6)
    for i, c in enumerate(d.contact[: d.ncon]):
        mujoco.mj_contactForce(m, d, i, f6)
        for g in (c.geom1, c.geom2):
            if m.geom(g).name in force:
                force[m.geom(g).name] += f6[0]
    for v in force.values():
        assert v == pytest.approx(grip / 2, rel=0.03)
    q = [d.qpos[m.jnt_qposadr[m.joint(f"hand_{s}_joint").id]] for s in ("left", "right")]
    assert q[0] == pytest.approx(0.02, abs=5e-4) and q[1] == pytest.approx(q[0], abs=1e-4)
    assert mjcf.warnings(m, d) == []


def test_free_closing_speed_is_about_the_real_hand():
    m, d = hand_model()
    jl = m.jnt_qposadr[m.joint("hand_left_joint").id]
    d.qpos[jl] = d.qpos[jl + 1] = 0.04
    d.ctrl[0] = 0.04
    mujoco.mj_forward(m, d)
    d.ctrl[0] = franka.CLOSE_CTRL_M
    for _ in range(40):  # 0.2 s
        mujoco.mj_step(m, d)
    speed = (0.04 - d.qpos[jl]) / 0.2
    assert speed == pytest.approx(35.0 / franka.FINGER_DAMPING, rel=0.15)


def test_weld_lead_tracks_a_commanded_motion():
    """With the feed-forward lead the welded hand follows a fast commanded motion to < 0.2 mm;
    without it, it lags by millimetres."""
    from labeling.motion import weld_targets

    m, d = hand_model()
    dt = m.opt.timestep
    t = np.arange(201) * dt
    pos = np.stack([0.05 * np.sin(2 * np.pi * 2 * t), 0.02 * (1 - np.cos(2 * np.pi * 2 * t)), 0.1 * t], -1)[None]
    rot = geo.mat_to_quat(geo.axis_angle_to_mat(np.array([1.0, 0.5, 0.0]), 0.2 * np.sin(2 * np.pi * 2 * t)))[None]
    errors = {}
    for name, lead in (("lead", franka.weld_lead()), ("none", (0.0, 0.0))):
        tp, tq = weld_targets(pos, rot, dt, lead)
        mujoco.mj_resetData(m, d)
        d.qpos[:3], d.qpos[3:7] = pos[0, 0], rot[0, 0]
        err = []
        for k in range(tp.shape[1]):
            d.mocap_pos[0], d.mocap_quat[0] = tp[0, k], tq[0, k]
            mujoco.mj_step(m, d)
            err.append(np.linalg.norm(d.qpos[:3] - pos[0, k + 1]))
        errors[name] = max(err)
    assert errors["lead"] < 2e-4
    assert errors["none"] > 2e-3
