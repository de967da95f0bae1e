"""Open-loop rollouts of one MjModel by three engines, with the same inputs and outputs.

`rollout(scene, qpos0, qvel0, controls, record, impl)` steps N worlds from (qpos0, qvel0)
with controls (N, T, nu) (control t is applied during step t) and returns the states after
the steps in `record`, plus a per-world `invalid` flag (a non-finite value, a speed over
SuccessRule.max_speed or the object beyond max_extent at any step).

- "c": MuJoCo's C engine through mujoco.rollout: native threads over worlds, no Python in the
  loop (the CPU path and the tests').
- "jax": MJX; one jitted function, vmap over worlds of a lax.scan over steps (the GPU path).
- "warp": the same MJX code with impl="warp" (MuJoCo Warp, `pip install mujoco-mjx[warp]`).
Both start from a zero warm start; C runs in float64, MJX in float32. Worlds of several
objects in one MJX program: `many_objects.rollout_many`.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from jaxgrasp.errors import InputError
from jaxgrasp.sim.config import check_impl
from jaxgrasp.sim.hull_batch import batched_hulls
from jaxgrasp.sim.scene import Scene

_C_CHUNK = 32  # worlds per mujoco.rollout call: bounds the (chunk, T, nstate) state buffer


@dataclass(frozen=True)
class Rollout:
    """qpos (N, R, nq), qvel (N, R, nv) after each recorded step; invalid (N,) bool."""

    qpos: np.ndarray
    qvel: np.ndarray
    invalid: np.ndarray


def _threads() -> int:
    return max(1, min(os.cpu_count() or 1, 32))


def _bad_c(scene: Scene, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    rule = scene.config.success
    pos = qpos[..., scene.obj_qpos : scene.obj_qpos + 3]
    finite = np.isfinite(qpos).all(axis=(1, 2)) & np.isfinite(qvel).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        fast = (np.abs(qvel) > rule.max_speed).any(axis=(1, 2))
        far = (np.abs(pos) > rule.max_extent).any(axis=(1, 2))
    return ~finite | fast | far


def _rollout_c(scene: Scene, qpos0, qvel0, controls, record) -> Rollout:
    from mujoco import rollout as mj_rollout

    m = scene.model
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    i_qpos = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
    i_qvel = i_qpos + m.nq
    data = mujoco.MjData(m)
    init = np.zeros((len(qpos0), mujoco.mj_stateSize(m, full)))
    for i in range(len(qpos0)):
        mujoco.mj_resetData(m, data)
        data.qpos[:], data.qvel[:] = qpos0[i], qvel0[i]
        mujoco.mj_getState(m, data, init[i], full)
    datas = [mujoco.MjData(m) for _ in range(_threads())]
    qpos, qvel, bad = [], [], []
    idx = np.asarray(record) - 1
    for a in range(0, len(init), _C_CHUNK):
        b = min(a + _C_CHUNK, len(init))
        state, _ = mj_rollout.rollout(
            m, datas, init[a:b], np.ascontiguousarray(controls[a:b]),
            control_spec=mujoco.mjtState.mjSTATE_CTRL, initial_warmstart=np.zeros((b - a, m.nv)),
        )  # fmt: skip
        qp, qv = state[:, :, i_qpos:i_qvel], state[:, :, i_qvel : i_qvel + m.nv]
        bad.append(_bad_c(scene, qp, qv))
        qpos.append(qp[:, idx].copy())
        qvel.append(qv[:, idx].copy())
    return Rollout(np.concatenate(qpos), np.concatenate(qvel), np.concatenate(bad))


def import_mjx():
    """mujoco.mjx; its import prints "Failed to import warp" to stdout when MuJoCo Warp is
    absent, which would corrupt `jaxgrasp sim --json`: that goes to stderr instead."""
    try:
        with contextlib.redirect_stdout(sys.stderr):
            from mujoco import mjx
    except ImportError:
        raise InputError("impl 'jax' needs MJX: pip install mujoco-mjx") from None
    return mjx


@functools.lru_cache(maxsize=4)
def mjx_model(scene: Scene, impl: str):
    mjx = import_mjx()
    if impl == "warp":
        try:
            import mujoco_warp  # noqa: F401
        except ImportError:
            raise InputError(
                "impl 'warp' needs MuJoCo Warp: pip install 'mujoco-mjx[warp]' (NVIDIA GPU)"
            ) from None
    return mjx.put_model(scene.model, impl=impl)


def bad_state_of(scene: Scene):
    """d -> bool: the world's state is NaN/Inf, moving faster than the success rule's
    max_speed, or its object beyond max_extent (an exploding state, reported invalid)."""
    import jax.numpy as jnp

    rule, o = scene.config.success, scene.obj_qpos

    def bad_of(d):
        finite = jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all()
        fast = jnp.abs(d.qvel).max() > rule.max_speed
        far = jnp.abs(d.qpos[o : o + 3]).max() > rule.max_extent
        return ~finite | fast | far

    return bad_of


def scan_rollout(mjx, mx, d, controls, segments: tuple[int, ...], bad_of):
    """MJX steps of data `d` under model `mx` for controls (T, nu) in one `lax.scan` (one
    compiled step body): (qpos (R, nq), qvel (R, nv)) after each recorded step count of
    `segments` (written into a small buffer instead of stacking all T states) and whether
    any state was bad."""
    import jax
    import jax.numpy as jnp

    marks = jnp.asarray(segments, jnp.int32)
    R = len(segments)
    buf = (jnp.zeros((R,) + d.qpos.shape, d.qpos.dtype),
           jnp.zeros((R,) + d.qvel.shape, d.qvel.dtype))  # fmt: skip

    def step(carry, xs):
        d, bad, (qb, vb) = carry
        u, t = xs
        d = mjx.step(mx, d.replace(ctrl=u))
        hit = (marks == t + 1)[:, None]
        qb, vb = jnp.where(hit, d.qpos[None], qb), jnp.where(hit, d.qvel[None], vb)
        return (d, bad | bad_of(d), (qb, vb)), None

    steps = jnp.arange(controls.shape[0], dtype=jnp.int32)
    (_, bad, (qb, vb)), _ = jax.lax.scan(step, (d, jnp.array(False), buf), (controls, steps))
    return qb, vb, bad


@functools.lru_cache(maxsize=16)  # a Table I sweep keeps its 10 scenes' runners
def _mjx_runner(scene: Scene, impl: str, segments: tuple[int, ...], linesearch: str = "early"):
    """A jitted (qpos0 (N, nq), qvel0 (N, nv), controls (N, T, nu)) -> (qpos (N, R, nq),
    qvel (N, R, nv), bad (N,)): vmap over worlds of a scan over steps, traced (at its first
    call for each shape) with the `linesearch` of `rollout` and, for impl "jax" with
    `PhysicsConfig.mjx_batch_hulls`, the object's hulls collided in one call per function
    (`hull_batch.batched_hulls`).

    `run.lower(n, steps)` traces it for n worlds and `steps` steps without compiling;
    `run.compiled` holds executables compiled ahead by `precompile`, keyed by (n, steps),
    which a call of those shapes uses instead of tracing again."""
    import jax
    import jax.numpy as jnp

    mjx = import_mjx()
    mx = mjx_model(scene, impl)
    bad_of = bad_state_of(scene)

    def one(qpos0, qvel0, controls):
        d = mjx.make_data(mx, impl=impl).replace(qpos=qpos0, qvel=qvel0)
        return scan_rollout(mjx, mx, d, controls, segments, bad_of)

    jitted = jax.jit(jax.vmap(one))
    early = impl == "jax" and linesearch == "early"
    compiled = {}

    batch = impl == "jax" and scene.config.physics.mjx_batch_hulls

    def tracing():  # jit traces inside the call, not before it
        stack = contextlib.ExitStack()
        stack.enter_context(early_exit_linesearch(early))
        stack.enter_context(batched_hulls(batch))
        return stack

    def run(qpos0, qvel0, controls):
        exe = compiled.get((qpos0.shape[0], controls.shape[1]))
        if exe is not None:
            return exe(qpos0, qvel0, controls)
        with tracing():
            return jitted(qpos0, qvel0, controls)

    def lower(n: int, steps: int):
        m, f32 = scene.model, jnp.float32
        specs = (jax.ShapeDtypeStruct((n, m.nq), f32), jax.ShapeDtypeStruct((n, m.nv), f32),
                 jax.ShapeDtypeStruct((n, steps, m.nu), f32))  # fmt: skip
        with tracing():
            return jitted.lower(*specs)

    run.jitted, run.lower, run.compiled = jitted, lower, compiled
    return run


def rollout_tracer(scene: Scene, record, impl: str = "jax", linesearch: str = "early"):
    """A function worlds -> the MJX rollout that `rollout(scene, ..., record, impl,
    linesearch)` runs on that many worlds for record[-1] steps, traced but not compiled (a
    jax `Lowered`; its `.compile()` is XLA's compile alone). Building the function puts
    MJX's model on the device; calling it only traces, so the two can be timed apart.
    impl "jax" or "warp"."""
    check_impl(impl)
    if impl == "c":
        raise ValueError("rollout_tracer: impl c has nothing to trace")
    if linesearch not in LINESEARCHES:
        raise ValueError(f"linesearch must be one of {LINESEARCHES}, got {linesearch!r}")
    record = tuple(int(r) for r in record)
    run = _mjx_runner(scene, impl, record, linesearch)
    return lambda worlds: run.lower(int(worlds), record[-1])


def clear_rollout_cache() -> None:
    """Forget the MJX rollouts built so far (traced functions and executables compiled ahead),
    so that the next rollout of a scene traces it afresh; with `jax.clear_caches()` it also
    compiles afresh."""
    _mjx_runner.cache_clear()


def precompile(jobs, impl: str = "jax", linesearch: str = "early",
               workers: int | None = None) -> float:  # fmt: skip
    """Compile the rollouts of several scenes ahead of their first call, in parallel.

    jobs: (scene, worlds, record) triples, record as `rollout` takes it (its last step is
    the rollout's length). Each is traced in turn (Python), then XLA compiles them on
    `workers` threads (default: one per job, at most the CPU count); XLA releases the GIL
    while it compiles, so a sweep over objects pays about its longest compile instead of
    their sum. The later `rollout` calls of exactly those shapes use these executables.
    impl "c" has nothing to compile. Returns the wall seconds.
    """
    from concurrent.futures import ThreadPoolExecutor

    check_impl(impl)
    if linesearch not in LINESEARCHES:
        raise ValueError(f"linesearch must be one of {LINESEARCHES}, got {linesearch!r}")
    if impl == "c":
        return 0.0
    t = time.perf_counter()
    todo = []
    for scene, n, record in jobs:
        record = tuple(int(r) for r in record)
        run = _mjx_runner(scene, impl, record, linesearch)
        key = (int(n), record[-1])
        if key not in run.compiled:
            todo.append((run, key, run.lower(*key)))
    if todo:

        def build(job):
            run, key, low = job
            run.compiled[key] = low.compile()

        n_threads = workers or min(len(todo), os.cpu_count() or 1)
        with ThreadPoolExecutor(max(1, n_threads)) as pool:
            list(pool.map(build, todo))
    return time.perf_counter() - t


def _while_loop(cond_fun, body_fun, init_val, max_iter):
    """MJX's `_while_loop_scan` (body_fun while cond_fun, at most max_iter times) as a
    while_loop: the same steps, so the same bits, but it stops once every world is done."""
    import jax

    def cond(carry):
        val, k = carry
        return (k < max_iter) & cond_fun(val)

    return jax.lax.while_loop(cond, lambda c: (body_fun(c[0]), c[1] + 1), (init_val, 0))[0]


@contextlib.contextmanager
def early_exit_linesearch(enabled: bool = True):
    """Trace MJX's solver with a line search that stops when it has converged.

    MJX runs its line search as a scan of `ls_iterations` steps (a `lax.cond` per step, so
    that it can be differentiated); under vmap every world then evaluates every step, while
    the worlds of a grasp need 4-8 on average and 24-26 at the 99th percentile (about the
    halvings that take a bracket to float32 resolution). A while_loop runs as many steps
    as the slowest world of the batch; each world's steps are the same, so the rollout's
    bits are the same (tested). Nothing here differentiates through the simulation. Only
    the tracing inside the block is affected; if MJX's private helper moves, MJX's own line
    search is used.
    """
    from mujoco.mjx._src import solver

    orig = getattr(solver, "_while_loop_scan", None)
    if not enabled or orig is None:
        yield
        return
    solver._while_loop_scan = _while_loop
    try:
        yield
    finally:
        solver._while_loop_scan = orig


def _rollout_mjx(scene: Scene, qpos0, qvel0, controls, record, impl, linesearch) -> Rollout:
    import jax.numpy as jnp

    run = _mjx_runner(scene, impl, tuple(int(r) for r in record), linesearch)
    qpos, qvel, bad = run(
        jnp.asarray(qpos0, jnp.float32),
        jnp.asarray(qvel0, jnp.float32),
        jnp.asarray(controls, jnp.float32),
    )
    return Rollout(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64), np.asarray(bad))


LINESEARCHES = ("early", "mjx")


def rollout(scene: Scene, qpos0, qvel0, controls, record, impl: str = "c",
            linesearch: str = "early") -> Rollout:  # fmt: skip
    """Step N worlds through controls (N, T, nu); states after the (1-based, increasing) steps
    in `record` (the last one must be T).

    linesearch (impl "jax"): "early", MJX's line search stopped once every world has
    converged (`early_exit_linesearch`), or "mjx", its fixed-length scan; the same states.
    """
    check_impl(impl)
    if linesearch not in LINESEARCHES:
        raise ValueError(f"linesearch must be one of {LINESEARCHES}, got {linesearch!r}")
    qpos0 = np.asarray(qpos0, np.float64).reshape(-1, scene.model.nq)
    qvel0 = np.asarray(qvel0, np.float64).reshape(-1, scene.model.nv)
    controls = np.asarray(controls, np.float64)
    record = [int(r) for r in record]
    if controls.shape != (len(qpos0), controls.shape[1], scene.model.nu):
        raise ValueError(f"controls: expected (N, T, {scene.model.nu}), got {controls.shape}")
    if record != sorted(set(record)) or record[0] < 1 or record[-1] != controls.shape[1]:
        raise ValueError(f"record steps {record} must increase from >= 1 to T")
    if impl == "c":
        return _rollout_c(scene, qpos0, qvel0, controls, record)
    return _rollout_mjx(scene, qpos0, qvel0, controls, record, impl, linesearch)
