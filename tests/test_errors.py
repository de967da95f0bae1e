"""Boundary checks on user clouds."""

import numpy as np
import pytest

from jaxgrasp.errors import InputError
from jaxgrasp.validate import check_cloud


def test_accepts_meters_and_returns_float32():
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (100, 3))
    out = check_cloud(pts)
    assert out.dtype == np.float32 and out.shape == (100, 3)
    np.testing.assert_allclose(out, pts, atol=1e-7)


@pytest.mark.parametrize(
    "points, words",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 2)), "shape (N, 3)"),
        (np.zeros((3,)), "shape (N, 3)"),
        ([["a", "b", "c"]], "numeric"),
        (np.array([[0.0, 0.0, np.nan], [0.0, 0.1, 0.0]]), "NaN or Inf"),
        (np.array([[0.0, 0.0, np.inf], [0.0, 0.1, 0.0]]), "NaN or Inf"),
        (np.random.default_rng(0).uniform(-100, 100, (50, 3)), "millimetres"),
    ],
)
def test_rejects_bad_clouds_with_a_named_reason(points, words):
    with pytest.raises(InputError, match=words.replace("(", r"\(").replace(")", r"\)")):
        check_cloud(points, name="cloud")


def test_a_single_point_is_not_a_cloud():
    with pytest.raises(InputError, match="1 point"):
        check_cloud(np.zeros((1, 3)))


def test_min_points():
    with pytest.raises(InputError, match="1 point"):
        check_cloud(np.zeros((1, 3)), min_points=64)
