"""Figures of grasps: 2F-85 wireframes over a cloud, before and after uncertainty rescoring."""

from __future__ import annotations

import dataclasses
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


def _cloud(ax, points, std, vmax):
    """The cloud: grey, or coloured by std in mm (the scatter, for the colour bar)."""
    if std is None:
        ax.scatter(*points.T, s=0.3, c="0.6")
        return None
    return ax.scatter(*points.T, s=0.3, c=std * 1e3, cmap="coolwarm", vmin=0.0, vmax=vmax)


def _draw_grasp(ax, pose, contact_points, colour, label: str) -> None:
    """One gripper wireframe, and its label at the TCP."""
    for line in gripper_lines(pose, contact_points, 0.04):
        ax.plot(*line.T, color=colour, lw=2)
    ax.text(*pose[:3, 3], label, color=colour, fontsize=8, fontweight="bold")


def _std_vmax(stds) -> float | None:
    vals = np.concatenate([np.asarray(s) for s in stds if s is not None] or [np.zeros(0)])
    return float(np.percentile(vals, 99) * 1e3) if len(vals) else None


def plot_grasps(
    points: np.ndarray,
    std: np.ndarray | None,
    result,
    path: str | os.PathLike,
    top: int = 5,
    title: str = "",
) -> Path:
    """Two panels: the `top` grasps by the scorer's S (before rescoring) and by S' (after).
    Each grasp is a gripper wireframe in its own colour, numbered by its rank in the panel
    (1 = best), over the cloud (grey, or coloured by std with a colour bar in mm); the
    legend names each grasp's colour and its rank in the other panel."""
    plt = figure_module()
    fig = plt.figure(figsize=(11, 5.2))
    top = min(top, len(result))
    colours = plt.get_cmap("tab10")(np.arange(10))
    picked = np.unique(np.concatenate([np.argsort(result.rank_before)[:top],
                                       np.argsort(result.rank_after)[:top]]))  # fmt: skip
    colour_of = {int(g): colours[k % 10] for k, g in enumerate(picked)}
    vmax, sc = _std_vmax([std]), None
    for i, (label, ranks) in enumerate((("before rescoring (S)", result.rank_before),
                                        ("after rescoring (S')", result.rank_after))):  # fmt: skip
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        sc = _cloud(ax, points, std, vmax) or sc
        for g in np.argsort(ranks)[:top]:
            _draw_grasp(ax, result.poses[g], result.contact_points[g], colour_of[int(g)],
                        str(int(ranks[g]) + 1))  # fmt: skip
        equal_axes(ax, points)
        ax.view_init(elev=30, azim=-60)
        ax.set_title(label)
    handles = [plt.Line2D([], [], color=colour_of[int(g)], lw=2,
                          label=f"S {int(result.rank_before[g]) + 1}, "
                          f"S' {int(result.rank_after[g]) + 1}") for g in picked]  # fmt: skip
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5), fontsize=8,
                   title="grasp: rank by S, by S'", title_fontsize=8)  # fmt: skip
    if sc is not None:
        fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="MC dropout std [mm]")
    if title:
        fig.suptitle(title)
    return save_and_close(plt, fig, path)


def _up_frame(up) -> np.ndarray:
    """A rotation (3, 3) taking `up` to +z (the identity for None): figures stand upright."""
    if up is None:
        return np.eye(3)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    x = np.cross(np.eye(3)[np.argmin(np.abs(u))], u)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u])


def plot_scene_grasps(clouds, stds, results, indices, path: str | os.PathLike, top: int = 3,
                      title: str = "", up=None) -> Path:  # fmt: skip
    """A scene's objects (their completed clouds, coloured by std) and each one's `top`
    grasps after rescoring, labelled "object.rank" in the object's own colour; a legend of
    the objects and the std colour bar (mm). up (3,): the scene's up in the clouds' frame;
    the figure is drawn with it pointing up (a camera-frame scene would hang otherwise)."""
    R = _up_frame(up)
    clouds = [np.asarray(c) @ R.T for c in clouds]
    turn = np.eye(4)
    turn[:3, :3] = R
    results = [dataclasses.replace(r, poses=turn @ r.poses,
                                   contact_points=np.asarray(r.contact_points) @ R.T)
               for r in results]  # fmt: skip
    plt = figure_module()
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    colours = plt.get_cmap("tab10")(np.arange(10))
    vmax, sc, handles = _std_vmax(stds), None, []
    for k, (pts, std, res, i) in enumerate(zip(clouds, stds, results, indices, strict=True)):
        sc = _cloud(ax, pts, std, vmax) or sc
        colour = colours[k % 10]
        for g in np.argsort(res.rank_after)[: min(top, len(res))]:
            _draw_grasp(ax, res.poses[g], res.contact_points[g], colour,
                        f"{i}.{int(res.rank_after[g]) + 1}")  # fmt: skip
        handles.append(plt.Line2D([], [], color=colour, lw=2,
                                  label=f"object {i}: {len(res)} grasp(s)"))  # fmt: skip
    equal_axes(ax, np.concatenate(clouds))
    ax.view_init(elev=30, azim=-60)
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 4), fontsize=8)
    if sc is not None:
        fig.colorbar(sc, ax=ax, shrink=0.6, label="MC dropout std [mm]")
    ax.set_title(title or f"{len(results)} object(s), the best {top} grasps of each (after "
                          "rescoring)")  # fmt: skip
    return save_and_close(plt, fig, path)
