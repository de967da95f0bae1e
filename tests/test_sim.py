"""Grasp trials on MuJoCo's C engine (impl "c"): scene, mount, IK, outcomes, determinism."""

import json

import mujoco
import numpy as np
import pytest
import trimesh

from jaxgrasp.cli import main
from jaxgrasp.errors import InputError
from jaxgrasp.grasp.gripper import ROBOTIQ_2F85
from jaxgrasp.sim import engines, kinematics, objects, trial_loop, trials
from jaxgrasp.sim.report import format_table
from jaxgrasp.sim.scene import GRIPPER_PREFIX, MOUNT_BODY, build_scene, scene_for

# A top grasp of the built-in box standing on its 7 x 5 cm face (12 cm tall): approach
# straight down, closing along world y (the 5 cm side), TCP 2.5 cm below the top.
TOP_DOWN = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


def grasp(position, rotation=TOP_DOWN):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, position
    return T


@pytest.fixture(scope="module")
def box(menagerie_root):
    return scene_for("box")


@pytest.fixture(scope="module")
def box_settled(box):
    T = np.eye(4)
    T[2, 3] = trials.SETTLE_DROP
    obj, bad = trials.settle(box, T[None])
    assert not bad.any()
    return obj


@pytest.fixture(scope="module")
def three_grasps(box, box_settled):
    """One execution of: a centred top grasp, the same grasp 12 cm beside the box, and a
    top grasp 1.35 m from the arm's base (its reach is 0.9 m)."""
    G = np.stack([grasp([0, 0, 0.095]), grasp([0, 0.12, 0.095]), grasp([0.85, 0, 0.1])])
    return trials.execute_grasps(box, box_settled, G[None], impl="c")


def test_box_scene_is_the_menagerie_arm_with_mjx_gripper(box):
    m = box.model
    assert m.nu == 8 and len(box.arm_qpos) == 7
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.timestep == 0.002
    assert m.opt.impratio == 10.0
    assert objects.MAX_HULL_VERTICES == 32 and box.obj.n_hull_vertices == (8,)
    np.testing.assert_allclose(box.obj.mass, 0.07 * 0.05 * 0.12 * 800.0, rtol=1e-3)
    pads = [m.geom(GRIPPER_PREFIX + p) for p in ("left_finger_pad", "right_finger_pad")]
    assert all(p.condim == 4 and p.priority == 1 for p in pads)


def test_mount_puts_the_tcp_between_the_open_pads(box):
    """The grasp frame's TCP is midway between the pads of the settled open hand, on the
    tool axis of the bracelet, x from the palm toward the fingertips, y pad to pad."""
    m, d = box.model, mujoco.MjData(box.model)
    d.qpos[box.arm_qpos] = box.q_home
    d.ctrl[box.arm_act] = box.q_home
    for _ in range(200):
        mujoco.mj_step(m, d)
    left, right = (d.geom_xpos[g] for g in box.pad_geoms)
    tcp, R = d.site_xpos[box.tcp_site], d.site_xmat[box.tcp_site].reshape(3, 3)
    np.testing.assert_allclose(tcp, (left + right) / 2, atol=1e-3)
    np.testing.assert_allclose(
        R[:, 1] @ (right - left) / np.linalg.norm(right - left), 1, atol=1e-3
    )
    bracelet = m.body(MOUNT_BODY).id
    Rb, pb = d.xmat[bracelet].reshape(3, 3), d.xpos[bracelet]
    local = Rb.T @ (tcp - pb)
    np.testing.assert_allclose(local[:2], 0, atol=1e-3)  # on the tool axis, -z of the bracelet
    assert 0.19 < -local[2] < 0.21  # 61.5 mm flange + ~140 mm to the pad centres
    np.testing.assert_allclose(Rb.T @ R[:, 0], [0, 0, -1], atol=1e-6)
    inner_gap = np.linalg.norm(right - left) - 2 * m.geom_size[box.pad_geoms[0], 0]
    assert ROBOTIQ_2F85.max_aperture <= inner_gap < ROBOTIQ_2F85.max_aperture + 0.005


def test_kinematics_match_mujoco(box):
    m, d = box.model, mujoco.MjData(box.model)
    rng = np.random.default_rng(0)
    q = box.q_home + rng.uniform(-0.5, 0.5, (4, 7))
    T_tcp = kinematics.forward_np(box.tcp, q)
    T_cam = kinematics.forward_np(box.camera, q)
    for i in range(4):
        d.qpos[box.arm_qpos] = q[i]
        mujoco.mj_fwdPosition(m, d)
        np.testing.assert_allclose(T_tcp[i, :3, 3], d.site_xpos[box.tcp_site], atol=1e-5)
        np.testing.assert_allclose(T_tcp[i, :3, :3].ravel(), d.site_xmat[box.tcp_site], atol=1e-5)
        cam = m.camera("wrist").id
        np.testing.assert_allclose(T_cam[i, :3, 3], d.cam_xpos[cam], atol=1e-5)
        R_mj = d.cam_xmat[cam].reshape(3, 3)
        np.testing.assert_allclose(T_cam[i, :3, 2], -R_mj[:, 2], atol=1e-5)  # OpenCV z forward


def test_centred_top_grasp_on_the_box_succeeds(three_grasps):
    o = three_grasps.outcomes
    assert o.success[0] and o.cause[0] is None
    assert o.pads_end[0].all() and o.lift[0] > 0.12 and o.slip[0] < 0.02


def test_grasp_beside_the_box_is_an_empty_close(three_grasps):
    o = three_grasps.outcomes
    assert three_grasps.plan.reachable[1]
    assert not o.success[1] and o.cause[1] == "empty_close"


def test_pose_out_of_reach_is_unreachable(three_grasps):
    o = three_grasps.outcomes
    assert not three_grasps.plan.reachable[2]
    assert not o.success[2] and o.cause[2] == "unreachable"


def test_planner_skip_flags_out_of_reach_and_collisions(box, box_settled):
    """feasible_grasps (Table I's planner skip): the centred and the beside grasps can be
    taken, the far one cannot, nor one whose pre-grasp puts the hand through the table."""
    from_below = np.stack([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]], axis=1)
    G = np.stack([grasp([0, 0, 0.095]), grasp([0, 0.12, 0.095]), grasp([0.85, 0, 0.1]),
                  grasp([0, 0, 0.03], from_below)])  # fmt: skip
    ok, plan = trials.feasible_grasps(box, box_settled.repeat(len(G), 0), G)
    assert ok.tolist() == [True, True, False, False]
    assert not plan.reachable[2]


def test_exploding_and_nan_states_are_invalid(box, box_settled, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the NaN warning to ./MUJOCO_LOG.TXT
    q0 = trials.scene_qpos(box, box.q_home[None].repeat(2, 0), box_settled.repeat(2, 0))
    q0[1, box.obj_qpos] = np.nan
    v0 = np.zeros((2, box.model.nv))
    v0[0, box.obj_dof + 2] = 200.0  # m/s: over SuccessRule.max_speed
    ctrl = np.zeros((2, 20, box.model.nu))
    ctrl[:, :, box.arm_act] = box.q_home
    out = engines.rollout(box, q0, v0, ctrl, [20], "c")
    assert out.invalid.all()


def test_same_seed_gives_the_same_outcome(box, capsys):
    """run_trials twice with one seed (once through `jaxgrasp sim --json`): same trial."""
    a = trial_loop.run_trials("box", 1, seed=3, completion=False)
    argv = ["sim", "--object", "box", "--trials", "1", "--seed", "3", "--no-completion", "--json",
            "--scorer", "antipodal"]
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    grasps = doc["trials"][0]["grasps"]
    assert len(grasps) == 5 and {"success", "cause", "pose"} <= set(grasps[0])
    assert [g["cause"] for g in grasps] == list(a.outcomes.cause)
    assert [g["success"] for g in grasps] == list(a.outcomes.success)
    np.testing.assert_allclose(doc["trials"][0]["object_pose"], a.object_pose[0], atol=1e-5)
    np.testing.assert_allclose([g["slip_m"] for g in grasps], a.outcomes.slip, atol=1e-5)
    assert all((g["cause"] is None) == g["success"] for g in grasps)
    assert "box:" in format_table(a)
    other = trials.random_placement(box, trials.trial_rng(4, 0))
    assert not np.allclose(other, trials.random_placement(box, trials.trial_rng(3, 0)))


def test_cli_sim_bad_input_is_exit_2(menagerie_root, capsys):
    assert main(["sim", "--object", "no_such_object"]) == 2
    assert "unknown object" in capsys.readouterr().err
    assert main(["sim", "--object", "box", "--trials", "0"]) == 2


def test_warp_without_mujoco_warp_is_a_clear_error(box):
    try:
        import mujoco_warp  # noqa: F401

        pytest.skip("mujoco_warp is installed")
    except ImportError:
        pass
    with pytest.raises(InputError, match="mujoco-mjx\\[warp\\]"):
        engines.rollout(box, box.model.qpos0[None], np.zeros((1, box.model.nv)),
                        np.zeros((1, 1, box.model.nu)), [1], "warp")  # fmt: skip


def test_hulls_over_mjx_limits_are_refused(box):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.03)  # 162 vertices
    with pytest.raises(InputError, match="over MJX's limit of 32"):
        objects.sim_object_from_hulls("ball", ball, [ball.vertices])
    pieces = objects.split_hull(ball.vertices)
    assert all(len(p) <= objects.MAX_HULL_VERTICES for p in pieces)
    volume = sum(trimesh.convex.convex_hull(p).volume for p in pieces)
    np.testing.assert_allclose(volume, ball.convex_hull.volume, rtol=1e-6)  # exact cuts
    obj = objects.sim_object_from_hulls("ball", ball, pieces)
    assert build_scene(obj).model.ngeom > len(pieces)


def test_reduce_hull_keeps_a_piece_inside_within_the_limit():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.03)  # 642 vertices
    piece = objects.reduce_hull(ball.vertices)
    assert 4 <= len(piece) <= objects.MAX_HULL_VERTICES
    assert np.linalg.norm(piece, axis=1).max() <= 0.03 + 1e-9  # inside the original hull
    # the extremes are kept: the piece spans the ball in every direction
    np.testing.assert_allclose(np.ptp(piece, axis=0), 0.06, rtol=0.15)
    assert trimesh.convex.convex_hull(piece).volume > 0.5 * ball.volume


def test_published_ycb_masses(ycb_root, menagerie_root):
    assert objects.sim_object("003_cracker_box").mass == pytest.approx(0.411)
    assert objects.YCB_MASS_KG["025_mug"] == 0.118


def test_missing_menagerie_is_a_clear_error(box, tmp_path, monkeypatch):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    with pytest.raises(InputError, match="MENAGERIE_ROOT"):
        build_scene(box.obj)


def test_unknown_object_is_refused(menagerie_root):
    with pytest.raises(InputError, match="unknown object"):
        objects.sim_object("no_such_object")


def test_ycb_hulls_are_within_mjx_limits(ycb_root, menagerie_root):
    obj = objects.sim_object("025_mug", ycb_root=ycb_root)
    assert max(obj.n_hull_vertices) <= objects.MAX_HULL_VERTICES
    assert len(obj.hulls) >= 54  # every V-HACD part, some cut in pieces
    assert 0.05 < obj.mass < 0.3  # 138 cm^3 of mug at 800 kg/m^3
    scene = build_scene(obj)
    assert len(scene.object_geoms) == len(obj.hulls)


def test_thin_hull_keeps_the_volume_of_a_many_vertex_box():
    # a box whose faces carry points 0.2 mm proud of them, like a V-HACD part of a carton:
    # about a hundred hull vertices, most of them nearly coplanar
    rng = np.random.default_rng(0)
    half = np.array([0.045, 0.05, 0.015])
    u = rng.uniform(-1, 1, (300, 3))
    axis = rng.integers(0, 3, 300)
    u[np.arange(300), axis] = np.sign(rng.uniform(-1, 1, 300))
    v = u * half + np.eye(3)[axis] * u[np.arange(300), axis, None] * 2e-4
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
    v = np.vstack([corners, v])
    hull = trimesh.convex.convex_hull(v)
    thin, kept = objects.thin_hull(hull.vertices)
    assert len(thin) <= objects.MAX_HULL_VERTICES and kept > 0.99
    assert trimesh.convex.convex_hull(thin).volume == pytest.approx(kept * hull.volume, rel=1e-9)
    assert np.all(hull.contains(thin * 0.999 + hull.centroid * 0.001))  # inside the hull
    (fitted,) = objects.fit_hull(hull.vertices)  # thinned: one hull, not a dozen cut pieces
    assert len(fitted) <= objects.MAX_HULL_VERTICES
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.03)  # 642 vertices
    pieces = objects.fit_hull(ball.vertices)
    assert all(len(p) <= objects.MAX_HULL_VERTICES for p in pieces)
    volume = sum(trimesh.convex.convex_hull(p).volume for p in pieces)
    assert volume >= objects.MIN_THINNED_VOLUME * ball.convex_hull.volume * (1 - 1e-9)


def test_mjx_contact_caps_shrink_mjx_arrays_and_leave_c_alone(menagerie_root):
    """The MJX caps are the model's numerics: MJX's contact slots and constraint rows
    shrink (the default caps, and lower ones further); MuJoCo's C engine steps the model
    exactly as without them."""
    from mujoco import mjx

    from jaxgrasp.sim.config import PhysicsConfig, SimConfig

    def caps(pairs, points):
        physics = PhysicsConfig(mjx_max_geom_pairs=pairs, mjx_max_contact_points=points)
        return scene_for("box", SimConfig(physics=physics))

    free, default, capped = caps(-1, -1), scene_for("box"), caps(4, 8)
    sizes = []
    for s in (free, default, capped):
        d = mjx.make_data(mjx.put_model(s.model))
        sizes.append((d._impl.contact.geom.shape[0], d._impl.efc_J.shape[0]))
    assert sizes[2][0] < sizes[1][0] < sizes[0][0], sizes
    assert sizes[2][1] < sizes[1][1] < sizes[0][1], sizes
    T = np.eye(4)
    T[2, 3] = trials.SETTLE_DROP
    a, _ = trials.settle(free, T[None], impl="c")
    b, _ = trials.settle(capped, T[None], impl="c")
    np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="mjx_max_contact_points"):
        PhysicsConfig(mjx_max_contact_points=0)
