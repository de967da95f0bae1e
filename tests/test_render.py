"""jaxgrasp.sim.render: offscreen frames of a grasp execution (MuJoCo C engine, OSMesa/EGL)."""

import numpy as np
import pytest

from jaxgrasp.errors import InputError
from jaxgrasp.sim import render

# A centred top grasp of the built-in box (7 x 5 x 12 cm, standing): approach straight down,
# closing along world y, TCP 2.5 cm below the top (as tests/test_sim.py).
TOP_DOWN = np.eye(4)
TOP_DOWN[:3, :3] = np.stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)
TOP_DOWN[:3, 3] = [0.0, 0.0, 0.095]
SIZE = (160, 120)  # small frames: OSMesa renders on the CPU


def test_gl_backend_follows_mujoco_gl_or_the_display(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "EGL")
    assert render.gl_backend() == "egl"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(render.sys, "platform", "linux")
    assert render.gl_backend() == "osmesa"
    monkeypatch.setenv("DISPLAY", ":0")
    assert render.gl_backend() == "glfw"


def test_configure_leaves_mujoco_gl_alone_once_mujoco_is_imported(monkeypatch):
    import mujoco  # noqa: F401

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setattr(render.sys, "platform", "linux")
    assert render.configure_offscreen_gl() == "osmesa"
    assert "MUJOCO_GL" not in render.os.environ  # too late to matter for mujoco.Renderer


@pytest.fixture(scope="module")
def box(menagerie_root):
    from jaxgrasp.sim import trials
    from jaxgrasp.sim.scene import scene_for

    scene = scene_for("box")
    T = np.eye(4)
    T[2, 3] = trials.SETTLE_DROP
    obj, bad = trials.settle(scene, T[None])
    assert not bad.any()
    return scene, obj


def _frames_or_skip(*args, **kwargs):
    try:
        return render.grasp_frames(*args, **kwargs)
    except render.RenderUnavailable as e:
        pytest.skip(f"no offscreen OpenGL here: {e}")


def test_rendering_disabled_is_a_clear_error_before_simulating(box, monkeypatch):
    scene, obj = box
    monkeypatch.setenv("MUJOCO_GL", "disable")
    called = []
    monkeypatch.setattr("jaxgrasp.sim.arm.plan_grasps", lambda *a: called.append(a))
    with pytest.raises(render.RenderUnavailable, match="MUJOCO_GL"):
        render.grasp_frames(scene, obj[0], TOP_DOWN, width=SIZE[0], height=SIZE[1])
    assert not called


def test_frames_of_a_held_top_grasp_follow_the_trial(box):
    from jaxgrasp.sim import trials

    scene, obj = box
    fr = _frames_or_skip(scene, obj[0], TOP_DOWN, width=SIZE[0], height=SIZE[1])
    assert fr.images.shape == (5, SIZE[1], SIZE[0], 3) and fr.images.dtype == np.uint8
    assert fr.labels == render.PHASE_FRAMES
    np.testing.assert_allclose(fr.times, fr.steps * scene.config.physics.timestep)
    assert fr.steps[0] == 0 and fr.steps[-1] == 2600
    assert 20 < fr.images.mean() < 235 and fr.images.std() > 10  # not blank
    assert np.abs(fr.images[0].astype(int) - fr.images[3]).mean() > 1  # the arm moved
    o = scene.obj_qpos
    lifted = fr.qpos[3, o + 2] - fr.qpos[0, o + 2]
    ex = trials.execute_grasps(scene, obj, TOP_DOWN[None, None])
    assert ex.outcomes.success[0]
    np.testing.assert_allclose(lifted, ex.outcomes.lift[0], atol=0.02)  # lift vs end of hold
    assert lifted > scene.config.success.min_lift


def test_frames_at_chosen_steps_and_bad_input(box):
    scene, obj = box
    fr = _frames_or_skip(scene, obj[0], TOP_DOWN, steps=[0, 1300], width=64, height=48)
    assert fr.images.shape == (2, 48, 64, 3) and fr.labels == ("step 0", "step 1300")
    fig = render.frame_strip(fr, title="box")
    assert len(fig.axes) == 2
    with pytest.raises(InputError, match="steps"):
        render.grasp_frames(scene, obj[0], TOP_DOWN, steps=[-1])
    with pytest.raises(InputError, match="qpos"):
        render.render_qpos(scene, np.zeros((1, 3)))
    far = TOP_DOWN.copy()
    far[0, 3] = 0.85  # 1.35 m from the arm's base: out of reach
    with pytest.raises(InputError, match="not reachable"):
        _frames_or_skip(scene, obj[0], far, width=64, height=48)


def test_closing_frees_the_gl_context_before_exit(box):
    """No GL context outlives its frames (one kept to exit fails in its own __del__)."""
    import gc

    scene, _ = box
    try:
        render._Offscreen(render.render_model(scene), 8, 8).close()
    except render.RenderUnavailable as e:
        pytest.skip(f"no offscreen OpenGL here: {e}")
    cls = render._context_class(render.gl_backend())
    gc.collect()
    assert not [o for o in gc.get_objects() if isinstance(o, cls)]
