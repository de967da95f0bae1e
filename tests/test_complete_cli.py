"""Cloud files and `jaxgrasp complete`: formats, the completion file, bad input."""

import numpy as np
import pytest
import trimesh

from jaxgrasp.cli import main
from jaxgrasp.data.cloud_io import read_cloud
from jaxgrasp.errors import InputError


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(700, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 0] = np.abs(d[:, 0])
    return (0.3 + 0.05 * d).astype(np.float32)  # a half sphere, 5 cm radius, off the origin


def _write_pcd(path, pts, binary):
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
    )
    if binary:
        path.write_bytes((header + "DATA binary\n").encode() + pts.astype("<f4").tobytes())
    else:
        body = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts)
        path.write_text(header + "DATA ascii\n" + body + "\n")


def test_every_format_reads_the_same_points(cloud, tmp_path):
    np.save(tmp_path / "c.npy", cloud)
    np.savez(tmp_path / "c.npz", points=cloud)
    trimesh.PointCloud(cloud).export(tmp_path / "c.ply")
    _write_pcd(tmp_path / "a.pcd", cloud, binary=False)
    _write_pcd(tmp_path / "b.pcd", cloud, binary=True)
    for name in ("c.npy", "c.npz", "c.ply", "a.pcd", "b.pcd"):
        np.testing.assert_allclose(read_cloud(tmp_path / name), cloud, atol=1e-6, err_msg=name)


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda p: p.with_suffix(".npy"), "no such file"),
        (
            lambda p: (p.with_suffix(".xyz").write_text("1 2 3"), p.with_suffix(".xyz"))[1],
            "unknown cloud format",
        ),
        (
            lambda p: (p.with_suffix(".npz").write_bytes(b"junk"), p.with_suffix(".npz"))[1],
            "cannot read",
        ),
        (
            lambda p: (np.save(p.with_suffix(".npy"), np.zeros((10, 2))), p.with_suffix(".npy"))[1],
            "shape",
        ),
        (
            lambda p: (
                np.save(p.with_suffix(".npy"), np.full((100, 3), 500.0) * np.arange(100)[:, None]),
                p.with_suffix(".npy"),
            )[1],
            "millimetres",
        ),
    ],
)
def test_bad_files_name_the_problem(tmp_path, make, words):
    with pytest.raises(InputError, match=words):
        read_cloud(make(tmp_path / "bad"))


def test_complete_writes_the_design_format(cloud, tiny_checkpoint, tmp_path, capsys):
    np.save(tmp_path / "a.npy", cloud)
    trimesh.PointCloud(cloud + 0.1).export(tmp_path / "b.ply")
    out = tmp_path / "out"
    args = [
        "complete",
        str(tmp_path / "a.npy"),
        str(tmp_path / "b.ply"),
        "--out-dir",
        str(out),
        "--checkpoint",
        str(tiny_checkpoint),
        "--num-samples",
        "4",
        "--save-samples",
    ]
    assert main(args) == 0
    with np.load(out / "a.npz") as z:
        assert z["points"].shape == (768, 3) and z["points"].dtype == np.float32
        assert z["std"].shape == (768,) and z["is_input"].sum() == 512
        assert np.all(z["std"][z["is_input"]] == 0) and np.all(z["std"][~z["is_input"]] > 0)
        assert z["samples"].shape == (4, 768, 3) and z["samples"].dtype == np.float16
        assert int(z["num_samples"]) == 4 and int(z["seed"]) == 0
        assert "sha256:" in str(z["checkpoint"])
        # the caller's frame: the input points are the caller's points
        inputs = {tuple(p) for p in cloud}
        assert all(tuple(p) in inputs for p in z["points"][z["is_input"]])
        first = z["points"].copy()
    assert (out / "b.npz").exists()
    assert main(args) == 0  # same seed, same output
    with np.load(out / "a.npz") as z:
        np.testing.assert_array_equal(z["points"], first)
        assert str(z["std_kind"]) == "point"
        point_std = z["std"].copy()
    assert main([*args, "--std", "surface"]) == 0  # same passes, the surface std
    with np.load(out / "a.npz") as z:
        np.testing.assert_array_equal(z["points"], first)
        assert str(z["std_kind"]) == "surface" and np.all(z["std"][z["is_input"]] == 0)
        assert np.all(z["std"] <= point_std + 5e-5) and z["std"].mean() < point_std.mean()


def test_complete_bad_input_writes_nothing(cloud, tiny_checkpoint, tmp_path, capsys):
    np.save(tmp_path / "good.npy", cloud)
    np.save(tmp_path / "tiny.npy", cloud[:10])
    out = tmp_path / "out"
    ck = ["--checkpoint", str(tiny_checkpoint)]
    rc = main(
        [
            "complete",
            str(tmp_path / "good.npy"),
            str(tmp_path / "tiny.npy"),
            "--out-dir",
            str(out),
            *ck,
        ]
    )
    assert rc == 2 and "10 point" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
    assert (
        main(
            [
                "complete",
                str(tmp_path / "good.npy"),
                "--out",
                str(tmp_path / "x.npz"),
                "--checkpoint",
                str(tmp_path / "nothing"),
            ]
        )
        == 2
    )
    assert not (tmp_path / "x.npz").exists()
    assert (
        main(
            [
                "complete",
                str(tmp_path / "good.npy"),
                str(tmp_path / "good.npy"),
                "--out",
                str(tmp_path / "x.npz"),
                *ck,
            ]
        )
        == 2
    )
