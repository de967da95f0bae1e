"""notebooks/explore.ipynb: committed clean, and it runs top to bottom headless on a CPU.

The notebook is executed by nbclient in a kernel of this interpreter (a kernelspec written
for sys.executable) with its default parameters: about a minute on 2 CPU cores, plus ~20 s
the first time, when CoACD decomposes the mug for the simulation (cached afterwards).
TEST_PARAMETERS, when not empty, are injected after the `parameters` cell as papermill does.
JAXGRASP_YCB_ROOT is removed from the kernel's environment: the default object is built in.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import nbformat
import numpy as np
import pytest

from jaxgrasp.errors import InputError

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "explore.ipynb"
# Injected after the parameters cell; empty: the defaults run. On a slower machine,
# {"NUM_PASSES": 16, "SCORER": "antipodal"} halves the time.
TEST_PARAMETERS: dict = {}
CELL_TIMEOUT_S = 900  # generous: the first cells compile the completion network
REQUIRED_PARAMETERS = ("OBJECT", "SEED", "PRESET", "CHECKPOINT", "NUM_PASSES")
# Paths of a particular machine must not be committed (outputs are cleared anyway): this
# checkout's parent folder, the home and temporary folders of the machine running the test,
# and any user folder of the usual systems.
SYSTEM_FOLDERS = ("root", "tmp", "mnt")  # top-level folders: the superuser's home, scratch
_HERE = {str(NOTEBOOK.parents[2]), str(Path.home()), tempfile.gettempdir()}
MACHINE_PATH = re.compile("|".join(
    [re.escape(p.rstrip("/") + "/") for p in sorted(_HERE) if p.strip("/")]
    + [r"/home/[^/\s\"]+/", r"/Users/[^/\s\"]+/", r"[A-Za-z]:\\\\"]
    + [f"/{top}/" for top in SYSTEM_FOLDERS]
))  # fmt: skip
PROBE_TAG = "NOTEBOOK_PROBE "
# The last cell the test appends: what the notebook computed, as one JSON line.
PROBE = r"""
import json
print("NOTEBOOK_PROBE " + json.dumps({
    "points": list(points.shape), "std": list(std.shape), "is_input": int(is_input.sum()),
    "samples": list(samples.shape), "num_passes": NUM_PASSES, "num_grasps": len(grasps),
    "robust": grasps.robust_score is not None, "ranks": list(ranks.shape),
    "taus": [float(t) for t in taus], "backend": BACKEND, "scene": scene is not None,
    "trial": None if trial is None else int(len(trial.outcomes.success)),
    "frames": None if frames is None else list(frames.images.shape),
    "frame_mean": None if frames is None else float(frames.images.mean()),
}))
"""


def _parameters_index(nb) -> int:
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"expected one cell tagged 'parameters', found {len(tagged)}"
    return tagged[0]


def _with_parameters(nb, parameters: dict):
    """Papermill's way: a cell tagged injected-parameters after the parameters cell."""
    if not parameters:
        return nb
    source = "\n".join(f"{k} = {v!r}" for k, v in parameters.items())
    cell = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
    nb.cells.insert(_parameters_index(nb) + 1, cell)
    return nb


def _kernel_manager(kernel_dir: Path):
    """A KernelManager whose kernel runs on sys.executable (this interpreter's packages)."""
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    name = "jaxgrasp-test-python"
    shutil.rmtree(kernel_dir / name, ignore_errors=True)
    write_kernel_spec(kernel_dir / name, overrides={"display_name": name})
    spec = json.loads((kernel_dir / name / "kernel.json").read_text())
    assert spec["argv"][0] == sys.executable
    ksm = KernelSpecManager(kernel_dirs=[str(kernel_dir)], ensure_native_kernel=False)
    return KernelManager(kernel_name=name, kernel_spec_manager=ksm)


def _failure(nb, err) -> str:
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                tb = re.sub(r"\x1b\[[0-9;]*m", "", "\n".join(out.get("traceback", [])))
                return f"cell {i} failed:\n--- source ---\n{cell.source}\n--- traceback ---\n{tb}"
    return f"notebook failed: {err}"


def execute_notebook(path: Path, parameters: dict, work_dir: Path, extra_cells=()):
    """The notebook at `path` executed with `parameters` injected and `extra_cells` (code)
    appended; returns (executed notebook, seconds). Fails the test with the failing cell's
    source and traceback."""
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb = _with_parameters(nbformat.read(path, as_version=4), parameters)
    nb.cells += [nbformat.v4.new_code_cell(src) for src in extra_cells]
    client = NotebookClient(
        nb,
        km=_kernel_manager(work_dir / "kernels"),
        timeout=CELL_TIMEOUT_S,
        allow_errors=False,
        resources={"metadata": {"path": str(path.parent)}},
    )
    t = time.perf_counter()
    try:
        client.execute()
    except CellExecutionError as e:
        pytest.fail(_failure(nb, e), pytrace=False)
    return nb, time.perf_counter() - t


def _outputs(nb):
    return [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]


def _text(nb) -> str:
    parts = []
    for out in _outputs(nb):
        if out.output_type == "stream":
            parts.append(out.text)
        elif "data" in out:
            parts.append(out.data.get("text/plain", ""))
    return "\n".join(parts)


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """(executed notebook, probe dict, seconds), run once for this module's tests."""
    mp = pytest.MonkeyPatch()
    mp.delenv("JAXGRASP_YCB_ROOT", raising=False)
    mp.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    try:
        nb, seconds = execute_notebook(
            NOTEBOOK, TEST_PARAMETERS, tmp_path_factory.mktemp("notebook"), [PROBE]
        )
    finally:
        mp.undo()
    lines = [ln for ln in _text(nb).splitlines() if ln.startswith(PROBE_TAG)]
    assert len(lines) == 1, "the probe cell printed nothing"
    return nb, json.loads(lines[0][len(PROBE_TAG) :]), seconds


def test_committed_notebook_is_clean():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"cell {i} has outputs"
    found = MACHINE_PATH.search(NOTEBOOK.read_text(encoding="utf-8"))
    assert found is None, f"machine path in the notebook: {found.group(0)!r}"
    params = nb.cells[_parameters_index(nb)].source
    for name in REQUIRED_PARAMETERS:
        assert re.search(rf"^{name} = ", params, re.M), f"parameter {name} missing"
    assert re.search(r"^NUM_PASSES = 60\b", params, re.M), "default T should be the paper's"


def test_notebook_runs_and_computes_the_method(executed):
    nb, probe, seconds = executed
    t = TEST_PARAMETERS.get("NUM_PASSES", 60)
    assert probe["num_passes"] == t
    assert probe["points"] == [8192, 3] and probe["std"] == [8192]
    assert probe["is_input"] == 2048 and probe["samples"] == [t, 8192, 3]
    assert 1 <= probe["num_grasps"] <= 15 and probe["robust"]
    w, k = probe["ranks"]
    assert k == probe["num_grasps"] and w == len(probe["taus"]) > 2
    assert probe["taus"][0] == pytest.approx(1.0)  # W_u = 0 against itself
    assert seconds < 900, f"the notebook took {seconds:.0f} s"


def test_notebook_shows_its_figures(executed):
    nb, probe, _ = executed
    outputs = _outputs(nb)
    plotly = sum("application/vnd.plotly.v1+json" in o.get("data", {}) for o in outputs)
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    tables = sum(
        "text/html" in o.get("data", {}) and "<table>" in o.data["text/html"] for o in outputs
    )
    # 3-D: partial view, std cloud, grippers; 2-D: std histogram, W_u sweep, robust score
    assert (plotly if probe["backend"] == "plotly" else images) >= 3
    assert images >= 3 and tables >= 4
    assert "Traceback" not in _text(nb)


def test_notebook_simulates_and_renders_a_trial(executed):
    nb, probe, _ = executed
    text = _text(nb)
    if not probe["scene"]:
        msg = "the notebook skipped the simulation: " + next(
            (ln for ln in text.splitlines() if "simulation skipped" in ln), "?"
        )
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " (CI must provide MENAGERIE_ROOT)")
        pytest.skip(msg)
    assert probe["trial"] is not None and 1 <= probe["trial"] <= 5, "no grasp was executed"
    if probe["frames"] is None:
        line = next((ln for ln in text.splitlines() if "rendering unavailable" in ln), "")
        assert line, "no frames and no reason given"
        pytest.skip(line)
    k, h, w, c = probe["frames"]
    assert (k, c) == (5, 3) and (w, h) == (480, 360)
    assert 20 < probe["frame_mean"] < 235, "the frames are blank"


# ------------------------------------------------ the notebook's helpers (jaxgrasp.viz.interactive)


def _fake_grasps(k: int = 6):
    """k grasps around a unit-cube-sized cloud: poses, contact points and two rankings."""
    from types import SimpleNamespace

    from jaxgrasp.grasp.gripper import ROBOTIQ_2F85, contact_points

    poses = np.tile(np.eye(4), (k, 1, 1))
    poses[:, :3, 3] = np.linspace(-0.05, 0.05, k)[:, None] * [1.0, 0.0, 0.0]
    widths = np.full(k, 0.05, np.float32)
    cps = np.asarray(contact_points(poses.astype(np.float32), widths, ROBOTIQ_2F85))
    ranks = np.arange(k)
    return SimpleNamespace(
        poses=poses, contact_points=cps, rank_before=ranks, rank_after=ranks[::-1].copy()
    )


def test_figures_fall_back_to_matplotlib():
    from matplotlib.figure import Figure

    from jaxgrasp.viz import interactive as iv

    rng = np.random.default_rng(0)
    points, std = rng.normal(size=(500, 3)) * 0.05, rng.uniform(0, 0.005, 500)
    fig = iv.cloud_figure(points, std, eye=[0.5, 0.0, 0.3], backend="matplotlib")
    assert isinstance(fig, Figure) and len(iv._mpl_axes(fig)) == 1
    assert len(fig.axes) == 2  # the 3-D axes and the colour bar (mm)
    fig = iv.grasps_figure(points, std, _fake_grasps(), top=5, backend="matplotlib")
    panels = iv._mpl_axes(fig)
    assert len(panels) == 2 and all(len(ax.lines) == 5 * 4 for ax in panels)  # 4 per gripper
    with pytest.raises(InputError, match="backend"):
        iv.figure_backend("bokeh")


def test_figures_with_plotly_and_without_it(monkeypatch):
    from jaxgrasp.viz import interactive as iv

    monkeypatch.setattr(iv, "plotly_available", lambda: False)
    assert iv.figure_backend("auto") == "matplotlib"
    with pytest.raises(InputError, match="plotly is not installed"):
        iv.figure_backend("plotly")
    monkeypatch.undo()
    pytest.importorskip("plotly")
    points = np.random.default_rng(1).normal(size=(300, 3)) * 0.05
    fig = iv.grasps_figure(points, np.full(300, 0.002), _fake_grasps(), top=3, eye=[1, 0, 0])
    assert iv.figure_backend() == "plotly" and len(fig.data) == 2 + 2 * 3
    assert fig.layout.scene2.aspectmode == "data" and fig.layout.scene.camera.eye.x > 0
    legend = [t.name for t in fig.data if t.showlegend is not False]
    assert legend == ["rank 1", "rank 2", "rank 3"]


def test_table_as_text_and_html():
    from jaxgrasp.viz.interactive import Table

    t = Table({"rank": np.arange(2), "S": np.array([0.5, 0.25])}, {"S": "{:.2f}"}, "cap")
    assert str(t).splitlines() == ["cap", "rank     S", "   0  0.50", "   1  0.25"]
    assert "<td>0.25</td>" in t._repr_html_() and "<caption>cap</caption>" in t._repr_html_()
    with pytest.raises(InputError, match="lengths"):
        Table({"a": [1], "b": [1, 2]})
