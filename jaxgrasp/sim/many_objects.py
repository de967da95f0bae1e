"""One MJX program for worlds of several objects: `rollout_many`.

Scenes of one structure (the same robot and setup, objects padded to one hull count:
`objects.pad_hulls`, `scene.padded_scene_for`) differ only in per-object data: the object's
mass, inertia, frame, geom sizes and hulls. Those become per-world data gathered inside one
traced step, so a sweep over objects traces and compiles once, and its worlds fill one batch.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from jaxgrasp.sim.engines import (
    LINESEARCHES,
    Rollout,
    bad_state_of,
    early_exit_linesearch,
    import_mjx,
    mjx_model,
    scan_rollout,
)
from jaxgrasp.sim.hull_batch import batched_hulls
from jaxgrasp.sim.scene import Scene

# Fields of MJX's Model that may differ between the scenes of one structure (objects padded to
# one hull count) without being per-world data: the JAX step never reads them (the meshes'
# raw arrays and counts: their convex data go through `hull_batch.hull_data`; `geom_sameframe`
# is the Warp step's; the hfield bounds are hfields').
_UNREAD = ("nmeshvert", "nmeshnormal", "nmeshface", "nmeshgraph", "nmeshpoly", "nmeshpolyvert",
           "nmeshpolymap", "nmeshtexvert", "mesh_vertadr", "mesh_vertnum", "mesh_faceadr",
           "mesh_bvhadr", "mesh_bvhnum", "mesh_normaladr", "mesh_normalnum", "mesh_graphadr",
           "mesh_texcoordadr", "mesh_texcoordnum", "mesh_polyadr", "mesh_polynum",
           "mesh_polyvertadr", "mesh_polyvertnum", "mesh_polymapadr", "mesh_polymapnum",
           "mesh_vert", "mesh_normal", "mesh_face", "mesh_facenormal", "mesh_graph",
           "mesh_texcoord", "mesh_facetexcoord", "mesh_polynormal", "mesh_polyvert",
           "mesh_polymap", "mesh_pos", "mesh_quat", "mesh_scale", "geom_sameframe",
           "_sizes", "_impl.geom_rbound_hfield", "_impl.mesh_convex")  # fmt: skip


def _differing_fields(models, prefix: str = "") -> dict[str, list]:
    """{dotted path: [value per model]} of the array fields whose values differ between the
    MJX models (same structure assumed); ValueError for a differing field of another kind."""
    import jax

    out = {}
    for f in dataclasses.fields(models[0]):
        path = prefix + f.name
        vals = [getattr(m, f.name) for m in models]
        if path in _UNREAD:
            continue
        if dataclasses.is_dataclass(vals[0]):
            out.update(_differing_fields(vals, path + "."))
            continue
        if isinstance(vals[0], jax.Array):
            arrs = [np.asarray(v) for v in vals]
            if len({a.shape for a in arrs}) > 1:
                raise ValueError(f"the scenes differ in the shape of {path}: not one structure")
            if not all(np.array_equal(a, arrs[0]) for a in arrs[1:]):
                out[path] = arrs
            continue
        try:
            same = all(np.array_equal(np.asarray(v), np.asarray(vals[0])) for v in vals[1:])
        except (TypeError, ValueError):
            same = all(v == vals[0] for v in vals[1:])
        if not same:
            raise ValueError(f"the scenes differ in {path}, which MJX treats as static: "
                             "not one structure")  # fmt: skip
    return out


@functools.lru_cache(maxsize=4)
def many_runner(scenes: tuple[Scene, ...], segments: tuple[int, ...], linesearch: str = "early"):
    """The MJX rollout of `engines` for scenes of one structure holding different objects
    (their hulls padded to one count, `objects.pad_hulls`): one jitted (qpos0 (N, nq), qvel0
    (N, nv), controls (N, T, nu), which (N,) int) -> (qpos, qvel, bad), world i stepping
    scenes[which[i]].

    The first scene's MJX model is the trace's constant; the fields that differ between the
    scenes (the object's mass, inertia, frame and geom sizes, and what MuJoCo derives from
    them: subtree masses, inverse weights, mean inertia) are stacked per scene and gathered
    per world, and the object's hulls collide with each world's own convex data
    (`hull_batch.hull_data`, padded to common sizes). Impl "jax" only (batched hulls)."""
    import jax
    import jax.numpy as jnp

    from jaxgrasp.sim import hull_batch

    mjx = import_mjx()
    mxs = [mjx_model(s, "jax") for s in scenes]
    first = scenes[0]
    mesh_ids = tuple(int(i) for i in first.model.geom_dataid[first.object_geoms])
    for s in scenes:
        ids = tuple(int(i) for i in s.model.geom_dataid[s.object_geoms])
        if s.model.nq != first.model.nq or ids != mesh_ids:
            raise ValueError("rollout_many: the scenes are not of one structure (pad their "
                             "objects to one hull count: objects.pad_hulls)")  # fmt: skip
    if len(mesh_ids) < 2:
        raise ValueError("rollout_many: pad the objects to at least 2 hulls")
    tables = {k: jnp.asarray(np.stack(v)) for k, v in _differing_fields(mxs).items()}
    convex = [mx._impl.mesh_convex[i] for mx in mxs for i in mesh_ids]
    stacked = hull_batch.stack_convex(convex)
    hulls = {k: jnp.asarray(v.reshape((len(scenes), len(mesh_ids)) + v.shape[1:]))
             for k, v in stacked.items()}  # fmt: skip
    base = mxs[0]
    bad_of = bad_state_of(first)

    def world(which):
        """(MJX model, hull data) of scene `which` (an int or a traced index); MJX's
        functions of that model, traced inside `hull_batch.hull_data(mesh_ids, data)`
        and `batched_hulls()`, treat the world as that scene."""
        mx = base.tree_replace({k: v[which] for k, v in tables.items()})
        return mx, {k: v[which] for k, v in hulls.items()}

    def one(qpos0, qvel0, controls, which):
        mx, own = world(which)
        d = mjx.make_data(base).replace(qpos=qpos0, qvel=qvel0)
        with hull_batch.hull_data(mesh_ids, own):
            return scan_rollout(mjx, mx, d, controls, segments, bad_of)

    jitted = jax.jit(jax.vmap(one))

    def run(qpos0, qvel0, controls, which):
        with early_exit_linesearch(linesearch == "early"), batched_hulls(True):
            return jitted(qpos0, qvel0, controls, which)

    run.jitted, run.tables, run.mesh_ids, run.world = jitted, tables, mesh_ids, world
    return run


def rollout_many(scenes, qpos0, qvel0, controls, which, record,
                 linesearch: str = "early") -> Rollout:  # fmt: skip
    """`rollout` with impl "jax" of worlds of several scenes in one compiled program: world i
    steps scenes[which[i]]. The scenes must be of one structure, the same robot and setup
    with objects padded to one hull count (`objects.pad_hulls`, `scene.padded_scene_for`);
    their objects' hulls and mass properties become per-world data (`many_runner`), so a
    sweep over objects traces and compiles once instead of once per object, and its worlds
    fill one batch. States as `rollout` gives them (the same up to float32 rounding)."""
    import jax.numpy as jnp

    scenes = tuple(scenes)
    if linesearch not in LINESEARCHES:
        raise ValueError(f"linesearch must be one of {LINESEARCHES}, got {linesearch!r}")
    m = scenes[0].model
    qpos0 = np.asarray(qpos0, np.float64).reshape(-1, m.nq)
    qvel0 = np.asarray(qvel0, np.float64).reshape(-1, m.nv)
    controls = np.asarray(controls, np.float64)
    which = np.asarray(which, np.int64).reshape(-1)
    record = [int(r) for r in record]
    if controls.shape != (len(qpos0), controls.shape[1], m.nu) or len(which) != len(qpos0):
        raise ValueError(f"controls (N, T, {m.nu}) and which (N,) must match qpos0's N worlds")
    if len(which) and (which.min() < 0 or which.max() >= len(scenes)):
        raise ValueError(f"which: scene indices must lie in [0, {len(scenes)})")
    if record != sorted(set(record)) or record[0] < 1 or record[-1] != controls.shape[1]:
        raise ValueError(f"record steps {record} must increase from >= 1 to T")
    if not scenes[0].config.physics.mjx_batch_hulls:
        raise ValueError("rollout_many needs PhysicsConfig.mjx_batch_hulls")
    run = many_runner(scenes, tuple(record), linesearch)
    f32 = jnp.float32
    qpos, qvel, bad = run(jnp.asarray(qpos0, f32), jnp.asarray(qvel0, f32),
                          jnp.asarray(controls, f32), jnp.asarray(which, jnp.int32))  # fmt: skip
    return Rollout(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64), np.asarray(bad))
