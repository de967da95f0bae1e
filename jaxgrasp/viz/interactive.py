"""Interactive 3-D figures of clouds and grasps for notebooks: plotly when it is installed,
matplotlib otherwise.

Every function takes `backend`: "plotly", "matplotlib" or "auto" (plotly if importable, else
matplotlib; `figure_backend` says which). A plotly figure is a `plotly.graph_objects.Figure`
(rotate, zoom and hover in a notebook); a matplotlib one is a `matplotlib.figure.Figure` with
3-D axes, made without pyplot, so a notebook shows it once, when it is displayed or returned.
Coordinates are meters in the frame of the points passed in (the scene's world frame in
the notebook: z up, table top at z = 0); colour values are shown in millimetres.
"""

from __future__ import annotations

import html
from collections.abc import Sequence

import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.viz.clouds import equal_axes, std_vmax
from jaxgrasp.viz.grasps import gripper_lines

BACKENDS = ("auto", "plotly", "matplotlib")
M_TO_MM = 1e3
# Stem drawn behind the palm of a gripper wireframe (m), as viz.grasps.plot_grasps draws it.
PALM_BACK = 0.04


def plotly_available() -> bool:
    """True when plotly can be imported."""
    try:
        import plotly.graph_objects  # noqa: F401
    except ImportError:
        return False
    return True


def figure_backend(backend: str = "auto") -> str:
    """The backend name, "plotly" or "matplotlib": `backend` checked, "auto" resolved."""
    if backend not in BACKENDS:
        raise InputError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "plotly" if plotly_available() else "matplotlib"
    if backend == "plotly" and not plotly_available():
        raise InputError("backend 'plotly': plotly is not installed (pip install plotly)")
    return backend


def _is_plotly(fig) -> bool:
    return type(fig).__module__.startswith("plotly")


def _rgb(colour) -> str:
    from matplotlib.colors import to_rgb

    r, g, b = (int(round(255 * c)) for c in to_rgb(colour))
    return f"rgb({r},{g},{b})"


def rank_colours(n: int) -> list:
    """n RGBA tuples, dark (rank 1) to light, viridis: the colours of `viz.grasps`."""
    from matplotlib import colormaps

    return [tuple(c) for c in colormaps["viridis"](np.linspace(0.0, 0.85, max(n, 1)))[:n]]


def _points(points, name: str = "points") -> np.ndarray:
    p = np.asarray(points, np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name}: expected shape (N, 3), got {p.shape}")
    return p


def _mpl_axes(fig) -> list:
    return [ax for ax in fig.axes if ax.name == "3d"]


def _scene_name(panel: int) -> str:
    return "scene" if panel == 1 else f"scene{panel}"


# ------------------------------------------------------------------------------- figures


def _mpl_figure(panels: int, titles: Sequence[str], title: str):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5 * panels, 5.0))
    for i in range(panels):
        ax = fig.add_subplot(1, panels, i + 1, projection="3d")
        ax.set_title(titles[i] if i < len(titles) else "")
    if title:
        fig.suptitle(title)
    return fig


def _plotly_figure(panels: int, titles: Sequence[str], title: str):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    if panels == 1:
        fig = go.Figure()
        if titles:
            title = title or titles[0]
    else:
        fig = make_subplots(
            rows=1,
            cols=panels,
            specs=[[{"type": "scene"}] * panels],
            subplot_titles=list(titles)[:panels],
            horizontal_spacing=0.02,
        )
    axis = lambda t: dict(title=t, showbackground=False)
    for i in range(panels):
        fig.layout[_scene_name(i + 1)].update(
            aspectmode="data", xaxis=axis("x [m]"), yaxis=axis("y [m]"), zaxis=axis("z [m]")
        )
    fig.update_layout(
        title=title or None,
        height=520,
        margin=dict(l=0, r=0, t=40, b=0),
        legend=dict(itemsizing="constant"),
    )
    return fig


def empty_figure(
    panels: int = 1, titles: Sequence[str] = (), title: str = "", backend: str = "auto"
):
    """A figure of `panels` side-by-side 3-D panels (axes in m) for clouds and grippers."""
    if panels < 1:
        raise InputError(f"panels: expected at least 1, got {panels}")
    if figure_backend(backend) == "plotly":
        return _plotly_figure(panels, titles, title)
    return _mpl_figure(panels, titles, title)


def add_cloud(
    fig,
    points,
    values=None,
    *,
    panel: int = 1,
    name: str = "points",
    colour="0.6",
    size: float = 1.5,
    value_label: str = "std [mm]",
    value_scale: float = M_TO_MM,
    vmax: float | None = None,
    colorbar: bool = True,
    legend: bool = True,
):
    """Add a cloud (N, 3) in meters to panel `panel` (1-based) of `fig`.

    values (N,): colour each point by value * value_scale (default: meters shown as mm), from
    0 to vmax (in the scaled unit; None: the largest value), blue to red; None: one `colour`.
    legend: list the cloud as `name` in the legend.
    """
    p = _points(points)
    v = None
    if values is not None:
        v = np.asarray(values, np.float32).reshape(-1) * value_scale
        if v.shape != (len(p),):
            raise InputError(f"values: expected shape ({len(p)},), got {v.shape}")
        vmax = float(v.max()) if vmax is None else float(vmax)
        vmax = vmax if vmax > 0 else 1.0
    if _is_plotly(fig):
        import plotly.graph_objects as go

        marker = dict(size=size, color=_rgb(colour))
        if v is not None:
            marker = dict(
                size=size,
                color=v,
                colorscale="RdBu_r",
                cmin=0.0,
                cmax=vmax,
                colorbar=dict(title=value_label, len=0.7) if colorbar else None,
                showscale=colorbar,
            )
        hover = "x %{x:.3f}<br>y %{y:.3f}<br>z %{z:.3f}" + (
            f"<br>{value_label} %{{marker.color:.2f}}" if v is not None else ""
        )
        fig.add_trace(
            go.Scatter3d(
                x=p[:, 0],
                y=p[:, 1],
                z=p[:, 2],
                mode="markers",
                name=name,
                showlegend=legend,
                marker=marker,
                hovertemplate=hover + "<extra></extra>",
                scene=_scene_name(panel),
            )
        )
        return fig
    ax = _mpl_axes(fig)[panel - 1]
    if v is None:
        ax.scatter(*p.T, s=size * 0.4, c=[colour], label=name if legend else None)
    else:
        sc = ax.scatter(
            *p.T,
            s=size * 0.4,
            c=v,
            cmap="coolwarm",
            vmin=0.0,
            vmax=vmax,
            label=name if legend else None,
        )
        if colorbar:
            fig.colorbar(sc, ax=ax, shrink=0.6, label=value_label)
    equal_axes(ax, p)  # `finish` sets them over every cloud of the panel
    return fig


def add_grippers(
    fig,
    poses,
    contact_points,
    *,
    panel: int = 1,
    colours=None,
    names: Sequence[str] | None = None,
    width: float = 5.0,
    palm_back: float = PALM_BACK,
    show_legend: bool = True,
):
    """Add 2F-85 wireframes (`viz.grasps.gripper_lines`: finger faces, palm, stem) of K grasps.

    poses (K, 4, 4) T_frame_grasp and contact_points (K, 8, 3), in the cloud's frame (m), as
    in a `GraspResult`. colours: K matplotlib colours (default: `rank_colours`, dark first);
    names: K legend entries. Grippers of the same name share a legend entry across panels.
    """
    poses, cps = np.asarray(poses, np.float64), np.asarray(contact_points, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or cps.shape != (len(poses), 8, 3):
        raise InputError(
            f"poses (K, 4, 4) and contact_points (K, 8, 3) expected, got "
            f"{poses.shape} and {cps.shape}"
        )
    k = len(poses)
    colours = rank_colours(k) if colours is None else list(colours)
    names = [f"grasp {i}" for i in range(k)] if names is None else list(names)
    for i in range(k):
        lines = gripper_lines(poses[i], cps[i], palm_back)
        if _is_plotly(fig):
            import plotly.graph_objects as go

            xyz = np.concatenate([np.vstack([ln, np.full((1, 3), np.nan)]) for ln in lines])
            fig.add_trace(
                go.Scatter3d(
                    x=xyz[:, 0],
                    y=xyz[:, 1],
                    z=xyz[:, 2],
                    mode="lines",
                    name=names[i],
                    legendgroup=names[i],
                    showlegend=show_legend,
                    connectgaps=False,
                    line=dict(color=_rgb(colours[i]), width=width),
                    scene=_scene_name(panel),
                    hoverinfo="name",
                )
            )
        else:
            ax = _mpl_axes(fig)[panel - 1]
            for j, ln in enumerate(lines):
                ax.plot(
                    *ln.T,
                    color=colours[i],
                    lw=width * 0.4,
                    label=names[i] if (j == 0 and show_legend) else None,
                )
    return fig


def _finish_mpl(fig, clouds: Sequence[np.ndarray], eye=None, legend: bool = True):
    allp = np.concatenate([np.asarray(c, np.float32).reshape(-1, 3) for c in clouds])
    for ax in _mpl_axes(fig):
        equal_axes(ax, allp)
        if eye is not None:
            d = np.asarray(eye, np.float64) - allp.mean(0)
            ax.view_init(
                elev=float(np.degrees(np.arctan2(d[2], np.hypot(d[0], d[1])))),
                azim=float(np.degrees(np.arctan2(d[1], d[0]))),
            )
        if legend and len(ax.get_legend_handles_labels()[0]) > 1:
            ax.legend(loc="upper left", fontsize=7, markerscale=6)
    return fig


def _eye_plotly(fig, clouds: Sequence[np.ndarray], eye) -> None:
    """Start the plotly view looking from `eye` (world, m) toward the clouds' centre."""
    if eye is None:
        return
    allp = np.concatenate([np.asarray(c, np.float32).reshape(-1, 3) for c in clouds])
    lo, hi = allp.min(0), allp.max(0)
    d = np.asarray(eye, np.float64) - (lo + hi) / 2
    # plotly's eye is in units of the (aspectmode "data") scene box, largest side = 1
    d = d / np.linalg.norm(d) * 1.8 * (hi - lo) / (hi - lo).max()
    for key in fig.layout:
        if key.startswith("scene"):
            fig.layout[key].camera = dict(eye=dict(x=d[0], y=d[1], z=d[2]), up=dict(x=0, y=0, z=1))


def finish(fig, clouds: Sequence[np.ndarray], eye=None):
    """Equal axes over `clouds` (matplotlib) and the initial view from `eye` (world, m;
    e.g. the depth camera's position, to start from the camera's side); returns fig."""
    if _is_plotly(fig):
        _eye_plotly(fig, clouds, eye)
        return fig
    return _finish_mpl(fig, clouds, eye)


def cloud_figure(points, values=None, *, title: str = "", eye=None, backend: str = "auto", **kw):
    """One 3-D panel of a cloud (N, 3) (m), coloured by `values` (N,) (shown in mm by default)
    or grey without them; the view starts from `eye` (m) when given; `kw` go to `add_cloud`."""
    fig = empty_figure(1, (), title, backend)
    add_cloud(fig, points, values, **kw)
    return finish(fig, [points], eye)


def grasps_figure(
    points, std, result, *, top: int = 5, title: str = "", eye=None, backend: str = "auto"
):
    """Two panels: the `top` grasps of a `GraspResult` by S (before rescoring) and by S'
    (after), as 2F-85 wireframes coloured by rank over the cloud (coloured by std in mm when
    given). points (N, 3) and the grasps in the same frame (m)."""
    titles = (f"top {top} by S (before rescoring)", f"top {top} by S' (after rescoring)")
    fig = empty_figure(2, titles, title, backend)
    colours = rank_colours(top)
    vmax = None if std is None else std_vmax(std, np.asarray(std) == 0)
    for panel, ranks in ((1, result.rank_before), (2, result.rank_after)):
        add_cloud(
            fig, points, std, panel=panel, size=1.2, vmax=vmax, colorbar=panel == 2, legend=False
        )
        order = np.argsort(np.asarray(ranks), kind="stable")[:top]
        add_grippers(
            fig,
            result.poses[order],
            result.contact_points[order],
            panel=panel,
            colours=[colours[r] for r in range(len(order))],
            names=[f"rank {r + 1}" for r in range(len(order))],
            show_legend=panel == 1,
        )
    return finish(fig, [points], eye)


# --------------------------------------------------------------------------------- tables


class Table:
    """Columns of equal length shown as an HTML table in a notebook and as text elsewhere.

    columns: name -> sequence; formats: name -> a format spec ("{:.3g}") applied per cell.
    """

    def __init__(
        self, columns: dict[str, Sequence], formats: dict[str, str] | None = None, caption: str = ""
    ):
        lengths = {len(v) for v in columns.values()}
        if len(lengths) > 1:
            raise InputError(f"table: columns of different lengths {sorted(lengths)}")
        self.columns = {k: list(v) for k, v in columns.items()}
        self.formats = dict(formats or {})
        self.caption = caption

    def _cells(self) -> list[list[str]]:
        def cell(name, x):
            if isinstance(x, np.generic):
                x = x.item()
            fmt = self.formats.get(name)
            return fmt.format(x) if fmt and isinstance(x, int | float) else str(x)

        return [[cell(k, v[i]) for k, v in self.columns.items()] for i in range(len(self))]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()), []))

    def __str__(self) -> str:
        head, rows = list(self.columns), self._cells()
        w = [max([len(h), *(len(r[j]) for r in rows)]) for j, h in enumerate(head)]
        lines = [self.caption] if self.caption else []
        lines.append("  ".join(h.rjust(w[j]) for j, h in enumerate(head)))
        lines += ["  ".join(c.rjust(w[j]) for j, c in enumerate(r)) for r in rows]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return str(self)

    def _repr_html_(self) -> str:
        esc = html.escape
        head = "".join(f"<th>{esc(h)}</th>" for h in self.columns)
        body = "".join(
            "<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in self._cells()
        )
        cap = f"<caption>{esc(self.caption)}</caption>" if self.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
