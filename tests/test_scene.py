"""Raw tabletop scenes in the camera frame: segmentation (the table, up, every object), the
batched completion and grasps of each object, the command line on clouds and depth images,
and the bad inputs a user is told about. Scenes are rendered with the project's own camera
(the table and 1-3 built-in objects, the sensor model on)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from jaxgrasp.cli import main
from jaxgrasp.data.camera import (
    CameraIntrinsics,
    SensorConfig,
    apply_sensor,
    backproject,
    look_at,
    render_depth,
)
from jaxgrasp.data.procedural import make_builtin
from jaxgrasp.data.scene import PlacementConfig, place_on_table
from jaxgrasp.data.scene_segment import segment_scene
from jaxgrasp.data.views import complete_cloud

INTR = CameraIntrinsics()
EYES = ((0.45, -0.35, 0.45), (-0.3, 0.5, 0.55))
SMALL = ["--num-samples", "4", "--candidate-samples", "64"]


def render_scene(names, seed=0, eye=EYES[0]):
    """(depth (H, W) m, camera-frame points (N, 3), T_world_cam, the posed meshes)."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(-0.12, 0.12, len(names)) if len(names) > 1 else [0.0]
    meshes = []
    for name, x in zip(names, xs, strict=True):
        m = make_builtin(name)
        T = place_on_table(m, rng, PlacementConfig(xy_center=(float(x), 0.0), xy_range=0.01))
        meshes.append(m.copy().apply_transform(T))
    T_cam = look_at(np.array(eye), np.array([0.0, 0.0, 0.05]))
    depth, nd, _ = render_depth(trimesh.util.concatenate(meshes), T_cam, INTR)
    depth = apply_sensor(depth, nd, SensorConfig(), rng)
    return depth, backproject(depth, INTR)[0], T_cam, meshes


@pytest.mark.parametrize("names", [["mug"], ["can", "box"], ["can", "mug", "box"]])
@pytest.mark.parametrize("eye", EYES)
def test_segmentation_finds_every_object_and_up(names, eye):
    _, pts, T_cam, meshes = render_scene(names, eye=eye)
    seg = segment_scene(pts, np.random.default_rng(0))
    assert len(seg.objects) == len(names)
    angle = np.degrees(np.arccos(np.clip(seg.up @ T_cam[2, :3], -1.0, 1.0)))
    assert angle < 2.0  # the table's normal is world z, seen in the camera frame
    world = pts @ T_cam[:3, :3].T + T_cam[:3, 3]
    found = sorted(int(np.argmin([np.linalg.norm(m.centroid[:2] - world[o].mean(0)[:2])
                                  for m in meshes])) for o in seg.objects)  # fmt: skip
    assert found == list(range(len(names)))  # each object once
    assert np.all(np.abs(world[seg.table, 2]) < 0.01)  # the table's points lie at z = 0


@pytest.fixture(scope="module")
def shipped():
    from jaxgrasp.perception import load_models

    return load_models(None, ["antipodal"])[0]


def test_camera_frame_scene_completes_as_well_as_the_world_frame(shipped):
    """Each object completed from the camera-frame scene (up from the table) within 1.5x of
    the CD-L1 of the same points given in the world frame, with grasps on each, every grasp
    above the table and in the camera frame."""
    from jaxgrasp.grasp.detect import hand_box_corners
    from jaxgrasp.grasp.gripper import ROBOTIQ_2F85
    from jaxgrasp.models.metrics import cloud_metrics
    from jaxgrasp.perception import PerceiveConfig, perceive, perceive_scene

    _, pts, T_cam, meshes = render_scene(["can", "mug"])
    config = PerceiveConfig(num_samples=4)
    scene = perceive_scene(pts, shipped, 0, config)
    assert len(scene.objects) == 2 and scene.indices == [0, 1]
    R, t = T_cam[:3, :3], T_cam[:3, 3]
    for seen in scene.objects:
        world = seen.points @ R.T + t
        mesh = min(meshes, key=lambda m: np.linalg.norm(m.centroid[:2] - world.mean(0)[:2]))
        truth = complete_cloud(mesh, 8192)
        in_world = perceive(seen.cloud @ R.T + t, shipped, 0, config)
        ours, ref = cloud_metrics(world, truth).cd_l1, cloud_metrics(in_world.points, truth).cd_l1
        assert ours < 1.5 * ref
        assert len(seen.grasps) > 0
        plane, corners = scene.segments.plane, hand_box_corners(ROBOTIQ_2F85)
        for pose in seen.grasps.poses:  # no hand reaches below the table
            assert np.all((corners @ pose[:3, :3].T + pose[:3, 3]) @ plane[:3] + plane[3] >= -1e-5)


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """The same two-object scene as a camera-frame cloud, a 16-bit PNG in mm and an .npz
    with depth and K (Contact-GraspNet's layout)."""
    from PIL import Image

    d = tmp_path_factory.mktemp("scene")
    depth, pts, T_cam, _ = render_scene(["can", "mug"], seed=1)
    np.save(d / "scene.npy", pts)
    np.save(d / "pose.npy", T_cam)
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(d / "depth.png")
    np.savez(d / "cgn.npz", depth=depth.astype(np.float32), K=INTR.K)
    return d


def test_command_line_grasps_each_object_of_clouds_and_depth_images(scene_files, capsys):
    d, docs = scene_files, {}
    intr = ["--fx", str(INTR.fx), "--fy", str(INTR.fy), "--cx", str(INTR.cx),
            "--cy", str(INTR.cy)]  # fmt: skip
    for name, extra in (("scene.npy", []), ("depth.png", intr), ("cgn.npz", [])):
        assert main(["grasp", str(d / name), "--json", *SMALL, *extra]) == 0
        docs[name] = json.loads(capsys.readouterr().out)
    for doc in docs.values():
        assert [o["object"] for o in doc["objects"]] == [0, 1]
        assert all(len(o["grasps"]) > 0 for o in doc["objects"])
        np.testing.assert_allclose(doc["up"], docs["scene.npy"]["up"], atol=0.02)
    # the camera pose gives up; --object picks one object; --figure draws its grasps
    fig = d / "grasps.png"
    assert main(["grasp", str(d / "scene.npy"), "--json", *SMALL, "--camera-pose",
                 str(d / "pose.npy"), "--object", "1", "--figure", str(fig)]) == 0  # fmt: skip
    one = json.loads(capsys.readouterr().out)
    assert [o["object"] for o in one["objects"]] == [1] and fig.stat().st_size > 10_000
    # complete writes one file per object, with its table; grasp then uses that table
    out = d / "completed"
    assert main(["complete", str(d / "scene.npy"), "--out-dir", str(out), "--num-samples",
                 "4"]) == 0  # fmt: skip
    assert "wrote" in capsys.readouterr().out
    files = sorted(p.name for p in out.iterdir())
    assert files == ["scene_object0.npz", "scene_object1.npz"]
    assert "support_plane" in np.load(out / files[0]).files
    assert main(["grasp", str(out / files[0]), "--json", *SMALL[2:]]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["filters"].get("table", 0) > 0 and doc["grasps"][0]["w_u"] > 0  # rescored


@pytest.mark.parametrize(
    "make, argv, words",
    [
        (lambda x: x / np.abs(x).max() * 0.53, [], "normalised coordinates"),
        (lambda x: x * 1000.0, [], "millimetres"),
        (lambda x: x * 0.03, [], "less than the 10 mm"),
        (lambda x: x, ["--scene", "no"], "pass --scene"),
        (lambda x: x, ["--object", "5"], "the scene has 2 object(s)"),
    ],
)
def test_bad_inputs_say_what_is_wrong(scene_files, tmp_path, capsys, make, argv, words):
    pts = np.load(scene_files / "scene.npy")
    if words in ("normalised coordinates", "less than the 10 mm"):
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(3000, 3))
        pts = pts / np.linalg.norm(pts, axis=1, keepdims=True) * 0.1
    np.save(tmp_path / "in.npy", make(pts).astype(np.float32))
    out = tmp_path / "out.json"
    rc = main(["grasp", str(tmp_path / "in.npy"), "--out", str(out), *SMALL, *argv])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_depth_png_without_intrinsics_names_them(scene_files, capsys):
    assert main(["grasp", str(scene_files / "depth.png")]) == 2
    assert "--fx --fy --cx --cy" in capsys.readouterr().err


def test_outputs_keep_the_umask(scene_files, tmp_path, capsys):
    import os

    old = os.umask(0o022)
    try:
        out = tmp_path / "g.json"
        main(["grasp", str(scene_files / "scene.npy"), "--out", str(out), *SMALL])
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644
