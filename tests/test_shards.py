"""Dataset shards: layout of docs/contracts.md, determinism, rejected-view accounting."""

import json

import numpy as np
import pytest

from jaxgrasp.data.shards import DatasetConfig, load_shards, make_dataset, resample_fps

CFG = DatasetConfig(views_per_object=2, seed=3, shard_size=3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    report = make_dataset(["box", "mug"], out, CFG, progress=False)
    return out, report


def test_shard_layout(dataset):
    out, report = dataset
    assert report.n_views == 4 and report.missing_views == 0
    assert sorted(report.shards) == ["builtin_0000.npz", "builtin_0001.npz"]
    data = load_shards(sorted(out.glob("*.npz")))
    assert data["partial"].shape == (4, 2048, 3) and data["partial"].dtype == np.float32
    assert data["complete"].shape == (4, 8192, 3)
    assert data["T_world_cam"].shape == (4, 4, 4)
    assert list(data["object"]) == ["box", "box", "mug", "mug"]
    assert set(data["split"]) == {"builtin"}
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["n_views"] == 4 and meta["config"]["seed"] == 3
    assert data["view"].shape == (4, len(meta["view_columns"]))
    # the partial lies on the object: within the complete cloud's bounds (+ noise margin)
    for p, c in zip(data["partial"], data["complete"], strict=True):
        assert np.all(p.min(0) > c.min(0) - 0.01) and np.all(p.max(0) < c.max(0) + 0.01)
        assert p[:, 2].min() > -0.005  # nothing below the table top


def test_views_do_not_depend_on_the_other_objects(dataset, tmp_path):
    out, _ = dataset
    make_dataset(["mug"], tmp_path, CFG, progress=False)
    alone = load_shards(sorted(tmp_path.glob("*.npz")))
    both = load_shards(sorted(out.glob("*.npz")))
    np.testing.assert_array_equal(alone["partial"], both["partial"][2:])
    np.testing.assert_array_equal(alone["complete"], both["complete"][2:])


def test_resample_fps_spreads_over_the_cloud():
    rng = np.random.default_rng(0)
    # a dense blob and 20 far points spaced wider than FPS's spacing in the blob
    # (about 5 mm for 2048 picks): FPS keeps every far point, random sampling would not
    t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    ring = np.stack([0.3 + 0.05 * np.cos(t), 0.05 * np.sin(t), np.zeros(20)], 1)
    pts = np.concatenate([rng.normal(0, 0.01, (5000, 3)), ring])
    out = resample_fps(pts.astype(np.float32))
    assert out.shape == (2048, 3)
    assert (out[:, 0] > 0.2).sum() == 20
    # every output point is one of the input points
    inputs = {tuple(p) for p in pts.astype(np.float32)}
    assert all(tuple(p) in inputs for p in out)


def test_unreadable_shard(tmp_path):
    from jaxgrasp.errors import InputError

    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="x.npz"):
        load_shards([bad])


def test_resample_fps_equals_the_jax_fps():
    import jax.numpy as jnp

    from jaxgrasp.ops import farthest_point_sample

    pts = np.random.default_rng(1).normal(size=(4096, 3)).astype(np.float32)
    idx = np.asarray(farthest_point_sample(jnp.asarray(pts), 2048))
    np.testing.assert_array_equal(resample_fps(pts), pts[idx])
    # fewer points than asked: every point, then repeats
    small = resample_fps(pts[:100])
    assert small.shape == (2048, 3) and len(np.unique(small, axis=0)) == 100


def test_own_mesh_files(tmp_path):
    """Mesh files are objects: views of them in shards, a split by file name, units checked."""
    import trimesh

    from jaxgrasp.data.objects import load_object, object_spec, resolve_object_list
    from jaxgrasp.data.shards import split_for
    from jaxgrasp.errors import InputError

    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box((0.05, 0.07, 0.12)).export(folder / "box_a.obj")
    trimesh.creation.cylinder(0.03, 0.1).export(folder / "cyl_b.stl")
    (folder / "notes.txt").write_text("not a mesh")
    names = resolve_object_list(f"dir:{folder}")
    assert [n.rsplit("/", 1)[-1] for n in names] == ["box_a.obj", "cyl_b.stl"]
    assert object_spec(names[0]).source == "file"
    assert np.allclose(load_object(names[0]).extents, [0.05, 0.07, 0.12])
    assert split_for(names[0]) == split_for(str(tmp_path / "elsewhere" / "box_a.obj"))
    report = make_dataset(names, tmp_path / "ds", CFG, progress=False)
    data = load_shards(sorted((tmp_path / "ds").glob("*.npz")))
    assert report.n_views == 4 and list(data["object"]) == [names[0]] * 2 + [names[1]] * 2
    c = data["complete"][0]  # a posed box: its diagonal, whatever the pose
    diag = np.linalg.norm([0.05, 0.07, 0.12])
    assert np.linalg.norm(c - c.mean(0), axis=1).max() == pytest.approx(diag / 2, abs=0.005)

    trimesh.creation.box((50.0, 70.0, 120.0)).export(folder / "in_mm.ply")
    with pytest.raises(InputError, match="millimetres"):
        load_object(str(folder / "in_mm.ply"))
    with pytest.raises(InputError, match="not found"):
        object_spec(str(folder / "missing.obj"))
    (folder / "broken.obj").write_text("v 0 0 0\nf 1 1 1\n")
    with pytest.raises(InputError, match="corrupt|parse"):
        load_object(str(folder / "broken.obj"))
    with pytest.raises(InputError, match="no mesh file"):
        resolve_object_list(f"dir:{tmp_path / 'ds'}")
