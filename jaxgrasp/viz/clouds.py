"""Figures of point clouds (matplotlib, headless)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.atomic import atomic_path


def figure_module():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def equal_axes(ax, points: np.ndarray) -> None:
    centre = (points.max(0) + points.min(0)) / 2
    half = (points.max(0) - points.min(0)).max() / 2 * 1.05
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Save a matplotlib figure atomically (temporary file, then rename)."""
    with atomic_path(path) as tmp:
        fig.savefig(
            tmp, dpi=120, bbox_inches="tight", format=Path(path).suffix.lstrip(".") or "png"
        )
    return Path(path)


def _two_sides(plt, figsize, points: np.ndarray, camera_position: np.ndarray, title: str):
    """A figure with two 3-D panels of `points`' bounds, seen from the camera's side and from
    the opposite side; returns the figure and the [(axes, is_camera_side)] list."""
    fig = plt.figure(figsize=figsize)
    cam_dir = camera_position - points.mean(0)
    azim = float(np.degrees(np.arctan2(cam_dir[1], cam_dir[0])))
    panels = []
    for i, (label, az) in enumerate((("camera side", azim), ("far side", azim + 180.0))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.view_init(elev=25, azim=az)
        equal_axes(ax, points)
        ax.set_title(label)
        panels.append((ax, i == 0))
    if title:
        fig.suptitle(title)
    return fig, panels


def save_and_close(plt, fig, path) -> Path:
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def plot_partial_view(
    partial: np.ndarray,
    complete: np.ndarray,
    camera_position: np.ndarray,
    path: str | os.PathLike,
    title: str = "",
) -> Path:
    """Two panels, world frame (m): the ground-truth surface with the partial view over it,
    seen from the camera's side, and the same from the opposite side (what the camera misses).
    """
    plt = figure_module()
    fig, panels = _two_sides(plt, (10, 4.8), complete, camera_position, title)
    for ax, camera_side in panels:
        # matplotlib has no depth test: draw the nearer cloud last
        layers = [(complete, 0.3, "0.75", "complete (ground truth)")]
        layers.insert(1 if camera_side else 0, (partial, 0.6, "tab:blue", "partial view"))
        for pts, size, colour, label in layers:
            ax.scatter(*pts.T, s=size, c=colour, label=label)
        if camera_side:
            ax.legend(loc="upper left", markerscale=8, fontsize=8)
    return save_and_close(plt, fig, path)


# The colour scale of a std cloud saturates at this percentile of the predicted points' std:
# a few outliers would wash out the rest.
STD_PERCENTILE = 98.0


def std_vmax(std, is_input=None, percentile: float = STD_PERCENTILE) -> float:
    """The colour-scale top (mm) of a std cloud (m): `percentile` of the predicted points
    (those not `is_input`; all when None); 1.0 when there are none."""
    s = np.asarray(std, np.float64)
    pred = s if is_input is None else s[~np.asarray(is_input, bool)]
    return float(np.percentile(pred, percentile)) * 1e3 if pred.size else 1.0


def plot_uncertainty(
    points: np.ndarray,
    std: np.ndarray,
    is_input: np.ndarray,
    camera_position: np.ndarray,
    path: str | os.PathLike,
    title: str = "",
) -> Path:
    """The completed cloud coloured by per-point std (blue low, red high; colour bar in mm),
    from the camera's side and from the far side, as in the paper's figures."""
    plt = figure_module()
    fig, panels = _two_sides(plt, (11, 4.8), points, camera_position, title)
    vmax = std_vmax(std, is_input)
    for ax, _ in panels:
        sc = ax.scatter(*points.T, s=0.6, c=std * 1e3, cmap="coolwarm", vmin=0.0, vmax=vmax)
    fig.colorbar(sc, ax=fig.axes, shrink=0.7, label="MC dropout std [mm]")
    return save_and_close(plt, fig, path)
