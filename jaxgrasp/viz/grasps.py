"""Figures of grasps: 2F-85 wireframes over a cloud, before and after uncertainty rescoring."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxgrasp.viz.clouds import equal_axes, figure_module, save_and_close


def gripper_lines(pose: np.ndarray, contact_points: np.ndarray, palm_back: float) -> list:
    """Polylines (each (k, 3), the pose's frame) of a parallel-jaw gripper: the two finger
    faces from the 8 contact points, the palm joining the fingers' backs, and the stem
    `palm_back` m behind the palm along -approach."""
    approach = pose[:3, 0]
    faces = [contact_points[:4], contact_points[4:]]
    lines = []
    for f in faces:
        order = np.argsort(f @ approach)  # two near the palm first, then the two at the tip
        near, tip = f[order[:2]], f[order[2:]]
        lines.append(np.stack([near[0], tip[0], tip[1], near[1], near[0]]))
    base = [f[np.argsort(f @ approach)[:2]].mean(0) for f in faces]
    lines.append(np.stack(base))
    mid = (base[0] + base[1]) / 2
    lines.append(np.stack([mid, mid - palm_back * approach]))
    return lines


def plot_grasps(
    points: np.ndarray,
    std: np.ndarray | None,
    result,
    path: str | os.PathLike,
    top: int = 5,
    title: str = "",
) -> Path:
    """Two panels: the `top` grasps by the scorer's S (before rescoring) and by S' (after),
    drawn as gripper wireframes coloured by rank (rank 1 darkest) over the cloud (grey, or
    coloured by std in mm when given)."""
    plt = figure_module()
    from matplotlib import cm

    fig = plt.figure(figsize=(11, 5))
    colours = cm.viridis(np.linspace(0.0, 0.85, top))
    for i, (label, ranks) in enumerate((("before rescoring (S)", result.rank_before),
                                        ("after rescoring (S')", result.rank_after))):  # fmt: skip
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        if std is None:
            ax.scatter(*points.T, s=0.3, c="0.6")
        else:
            ax.scatter(*points.T, s=0.3, c=std * 1e3, cmap="coolwarm", vmin=0.0)
        for g in np.argsort(ranks)[:top]:
            for line in gripper_lines(result.poses[g], result.contact_points[g], 0.04):
                ax.plot(*line.T, color=colours[ranks[g]], lw=2)
        equal_axes(ax, points)
        ax.view_init(elev=30, azim=-60)
        ax.set_title(label)
    handles = [plt.Line2D([], [], color=c, lw=2, label=f"rank {r + 1}") for r, c in
               enumerate(colours)]  # fmt: skip
    fig.legend(handles=handles, loc="lower center", ncol=top, fontsize=8)
    if title:
        fig.suptitle(title)
    return save_and_close(plt, fig, path)
