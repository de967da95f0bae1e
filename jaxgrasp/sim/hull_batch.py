"""MJX collision with a decomposed object's hulls batched: one call per collision function.

MJX groups geom pairs by collision function *and mesh*, because its convex routines need
a mesh's sizes to be static. A YCB object made of H convex hulls therefore gets H groups
per robot geom type (plane, capsule, box): 45 collision calls for the baseball's 15 hulls,
each traced and compiled on its own. Trace and compile time grow with the hull count
(`bench/sim.py --compile`), and on a GPU each call is a small kernel of its own.

`batched_hulls()` traces MJX's step with a collision stage that, for every group of a
non-mesh geom against one mesh, stacks the meshes' convex data (vertices, faces, normals,
edges, padded to common sizes by repeating their last entry, as MJX pads a mesh's own
faces) and runs the collision function once, vmapped over every pair with each pair's
mesh. Everything else is MJX's own: the same pairs, the same per-mesh broad-phase cap
(`max_geom_pairs`, nearest pairs of each mesh), the contacts put back in MJX's order, the
same per-condim cap (`max_contact_points`). Repeated vertices, faces and edges do not
change a support, a separating axis or a clipped polygon (MJX picks the first of equal
candidates), so the contacts are MJX's (tests/test_sim_jax.py compares them).

Mesh-mesh groups, hfields and a model that is not a constant of the trace are left to
MJX. If MJX's private collision layout moves, MJX's own collision is used.

`hull_data(mesh_ids, stacked)` goes one step further for scenes of one structure holding
different objects (`many_objects.rollout_many`): inside it, the hulls' convex data come from
`stacked` (arrays of the traced world's object) instead of the model's constants, so one
compiled step serves every object.
"""

from __future__ import annotations

import contextlib
import inspect
from dataclasses import dataclass

import numpy as np

_BOX_VERTS = 8  # mjx.mesh.box: MJX swaps a box-mesh pair when the mesh has more vertices
_FIELDS = ("vert", "face", "face_normal", "edge", "edge_face_normal")  # mjx ConvexMesh
# The hulls' convex data while `hull_data` is active: (mesh ids, {field: (H, ...) arrays}).
_OVERRIDE: dict = {"hulls": None}


@dataclass(frozen=True)
class _Bucket:
    """Groups (MJX keys) batched into one call: types, which side is the mesh, the raw
    collision function and its contacts per pair."""

    types: tuple[int, int]
    mesh_side: int
    fn: object
    ncon: int


def _raw(collide):
    """The undecorated collision function inside MJX's `collider` wrapper, or None."""
    try:
        cells = inspect.getclosurevars(collide).nonlocals
    except TypeError:
        return None
    fn = cells.get("collision_fn")
    return fn if callable(fn) else None


def _pad(a: np.ndarray, n: int, axis: int = 0) -> np.ndarray:
    """a padded to n along axis by repeating its last entry."""
    width = [(0, 0)] * a.ndim
    width[axis] = (0, n - a.shape[axis])
    return np.pad(a, width, mode="edge")


def _stack(convex, ids) -> dict[str, np.ndarray]:
    """The meshes' convex data, padded to common sizes and stacked (len(ids), ...)."""
    meshes = [{k: np.asarray(getattr(convex[i], k)) for k in _FIELDS} for i in ids]
    nv = max(c["vert"].shape[0] for c in meshes)
    nf = max(c["face"].shape[0] for c in meshes)
    kv = max(c["face"].shape[1] for c in meshes)
    ne = max(c["edge"].shape[0] for c in meshes)
    out = {k: [] for k in _FIELDS}
    for c in meshes:
        out["vert"].append(_pad(c["vert"], nv))
        out["face"].append(_pad(_pad(c["face"], kv, axis=1), nf))
        out["face_normal"].append(_pad(c["face_normal"], nf))
        out["edge"].append(_pad(c["edge"], ne))
        out["edge_face_normal"].append(_pad(c["edge_face_normal"], ne))
    return {k: np.stack(v) for k, v in out.items()}


def _stacked(m, ids) -> dict:
    """The convex data of meshes `ids`, stacked: from `hull_data` when it holds them all
    (each hull then takes its own row), else the model's, padded by `_stack`."""
    over = _OVERRIDE["hulls"]
    if over is None:
        return _stack(m._impl.mesh_convex, ids)
    mesh_ids, data = over
    row = {mid: i for i, mid in enumerate(mesh_ids)}
    if not all(mid in row for mid in ids):
        raise ValueError(f"hull_data: meshes {sorted(set(ids) - set(row))} have no data")
    rows = np.array([row[mid] for mid in ids])
    return {k: v[rows] for k, v in data.items()}


def stack_convex(convex) -> dict[str, np.ndarray]:
    """MJX ConvexMesh objects (a sequence) padded to common sizes and stacked: the `stacked`
    data `hull_data` takes (see `_stack`)."""
    return _stack(list(convex), range(len(convex)))


@contextlib.contextmanager
def hull_data(mesh_ids, stacked):
    """Inside the block, the collision of `batched_hulls` takes the convex data of meshes
    `mesh_ids` from `stacked` ({field: (len(mesh_ids), ...)}, as `stack_convex` gives; traced
    arrays allowed) instead of the model. Only the tracing inside the block is affected."""
    before = _OVERRIDE["hulls"]
    _OVERRIDE["hulls"] = (tuple(int(i) for i in mesh_ids), dict(stacked))
    try:
        yield
    finally:
        _OVERRIDE["hulls"] = before


def _plan(m, keys, cd):
    """{key: (tag, bucket, mesh id)} of the groups to batch, those of a tag (function,
    mesh side, other geom's data id, condim, swap) together: only tags of several groups."""
    from mujoco.mjx._src.types import GeomType

    mesh, hfield = int(GeomType.MESH), int(GeomType.HFIELD)
    convex = m._impl.mesh_convex
    out = {}
    for key in keys:
        types = tuple(int(t) for t in key.types)
        sides = [i for i in (0, 1) if types[i] == mesh]
        if len(sides) != 1 or hfield in types:
            continue
        side = sides[0]
        wrapped = cd._COLLISION_FUNC.get(key.types)
        fn = _raw(wrapped) if wrapped is not None else None
        if fn is None:
            continue
        mid = int(key.data_ids[side])
        # a box against a mesh of fewer vertices runs swapped in MJX: a bucket of its own
        # (with `hull_data`, every hull has the stacked size: one bucket, as its shapes say)
        small = _OVERRIDE["hulls"] is None and types[1 - side] == int(GeomType.BOX) and (
            np.asarray(convex[mid].vert).shape[0] < _BOX_VERTS
        )
        tag = (types, side, int(key.data_ids[1 - side]), int(key.condim), small)
        out[key] = (tag, _Bucket(types, side, fn, int(wrapped.ncon)), mid)
    by_tag = {}
    for key, (tag, _, _) in out.items():
        by_tag.setdefault(tag, []).append(key)
    return {k: out[k] for keys_ in by_tag.values() if len(keys_) > 1 for k in keys_}


def _collide(m, d, bucket: _Bucket, geom, hull_of_pair, stacked):
    """The bucket's collision function vmapped over pairs, each with its own mesh data."""
    import jax
    import jax.numpy as jnp
    from mujoco.mjx._src import mesh as mjx_mesh
    from mujoco.mjx._src.collision_types import ConvexInfo, GeomInfo
    from mujoco.mjx._src.types import GeomType

    g = (geom[:, 0], geom[:, 1])
    infos, axes = [], []
    for i in (0, 1):
        info = GeomInfo(d.geom_xpos[g[i]], d.geom_xmat[g[i]], m.geom_size[g[i]])
        if i == bucket.mesh_side:
            data = {k: jnp.asarray(v[hull_of_pair]) for k, v in stacked.items()}
            infos.append(ConvexInfo(info.pos, info.mat, info.size, **data))
            axes.append(0)
        elif bucket.types[i] == int(GeomType.BOX):
            box = mjx_mesh.box(info)
            infos.append(box)
            none = jax.tree_util.tree_map(lambda _: None, box)
            axes.append(none.replace(pos=0, mat=0, size=0, face=0, vert=0))
        else:
            infos.append(info)
            axes.append(0)
    dist, pos, frame = jax.vmap(bucket.fn, in_axes=axes)(*infos)
    if bucket.ncon > 1:
        return tuple(x.reshape((-1,) + x.shape[2:]) for x in (dist, pos, frame))
    return dist, pos, frame


def _run_buckets(m, d, plan, groups) -> dict:
    """{key: (dist, pos, frame)} of every planned group, one vmapped call per bucket, split
    back per group (pairs in the group's order, each pair's ncon contacts together)."""
    import jax.numpy as jnp

    members = {}
    for key, (tag, bucket, mid) in plan.items():
        members.setdefault(tag, (bucket, []))[1].append((key, mid))
    results = {}
    for bucket, items in members.values():
        ids = sorted({mid for _, mid in items})
        slot = {mid: i for i, mid in enumerate(ids)}
        sizes = [groups[key].geom.shape[0] for key, _ in items]
        hull = np.concatenate([np.full(n, slot[mid]) for n, (_, mid) in
                               zip(sizes, items, strict=True)])  # fmt: skip
        geom = jnp.concatenate([groups[key].geom for key, _ in items])
        out = _collide(m, d, bucket, geom, hull, _stacked(m, ids))
        start = 0
        for (key, _), n in zip(items, sizes, strict=True):
            a, b = start * bucket.ncon, (start + n) * bucket.ncon
            results[key] = tuple(x[a:b] for x in out)
            start += n
    return results


def _batched_collision(orig, cd):
    """A drop-in for MJX's `collision_driver.collision` with the hull groups batched."""
    import jax
    import jax.numpy as jnp

    def collision(m, d):
        if d._impl.ncon == 0:
            return d
        groups = cd._contact_groups(m, d)
        try:
            plan = _plan(m, list(groups), cd)
        except (AttributeError, TypeError, jax.errors.ConcretizationTypeError,
                jax.errors.TracerArrayConversionError):  # fmt: skip
            plan = {}  # a traced model or another MJX layout: MJX's own collision
        if not plan:
            return orig(m, d)
        max_pairs = cd._numeric(m, "max_geom_pairs")
        max_points = cd._numeric(m, "max_contact_points")

        def nearest(key, contact):  # MJX's broad phase: a group's nearest pairs
            if (max_pairs > -1 and contact.geom.shape[0] > max_pairs
                    and not set(key.types) & cd._GEOM_NO_BROADPHASE):  # fmt: skip
                pos1, pos2 = d.geom_xpos[contact.geom.T]
                size1, size2 = m.geom_rbound[contact.geom.T]
                dist = jax.vmap(jnp.linalg.norm)(pos2 - pos1) - (size1 + size2)
                _, idx = jax.lax.top_k(-dist, k=max_pairs)
                contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
            return contact

        groups = {key: nearest(key, c) for key, c in groups.items()}
        results = _run_buckets(m, d, plan, groups)
        for key, contact in groups.items():  # MJX's order
            func = cd._COLLISION_FUNC[key.types]
            if key in results:
                dist, pos, frame = results[key]
            else:
                dist, pos, frame = func(m, d, key, contact.geom)
            if func.ncon > 1:
                contact = jax.tree_util.tree_map(
                    lambda x, r=func.ncon: jnp.repeat(x, r, axis=0), contact
                )
            groups[key] = contact.replace(dist=dist, pos=pos, frame=frame)
        by_condim = {}
        for key, contact in groups.items():
            by_condim.setdefault(key.condim, []).append(contact)
        merged = []
        for condim in sorted(by_condim):
            contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *by_condim[condim])
            if max_points > -1 and contact.geom.shape[0] > max_points:
                _, idx = jax.lax.top_k(-contact.dist, k=max_points)
                contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
            merged.append(contact)
        contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *merged)
        return d.tree_replace({"_impl.contact": contact})

    return collision


@contextlib.contextmanager
def batched_hulls(enabled: bool = True):
    """Trace MJX inside the block with the hull groups batched (see the module's doc)."""
    try:
        from mujoco.mjx._src import collision_driver as cd

        orig = cd.collision
        needed = (cd._contact_groups, cd._numeric, cd._COLLISION_FUNC, cd._GEOM_NO_BROADPHASE)
    except (ImportError, AttributeError):
        needed = None
    if not enabled or needed is None:
        yield
        return
    cd.collision = _batched_collision(orig, cd)
    try:
        yield
    finally:
        cd.collision = orig
