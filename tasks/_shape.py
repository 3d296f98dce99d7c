"""A part's shape as numbers: its mass and a basis-point-set (BPS) encoding of its collision geometry.

    features = shape_features(model, "knife")        # (SHAPE_DIM,): mass / MASS_SCALE, then BPS / BPS_RADIUS

The authors' release gives each part token its mass and a 128-number BPS code (fixed basis points
in a sphere of radius 0.2 m, each feature the distance from a basis point to the part's surface).
Here the surface is sampled on every collision geom of the part's subtree (MuJoCo's primitives,
or a mesh's vertices), in the part's own body frame at the model's reference pose, so the code does
not change with where the part is; it is computed once per scene. Both numbers are divided by
fixed physical scales, so that a policy can read them without a running normaliser (constant in
training, a normaliser would blow any change at evaluation up to its clip).
"""
import mujoco
import numpy as np

BPS_POINTS = 128          # basis points, as the authors' release
BPS_RADIUS = 0.2          # m: the basis points fill a ball of this radius around the part's body origin
BPS_SEED = 0              # the basis points are the same for every part, task and run
SURFACE_SAMPLES = 512     # surface points per geom
MASS_SCALE = 1.0          # kg
SHAPE_DIM = 1 + BPS_POINTS


def basis_points(n=BPS_POINTS, radius=BPS_RADIUS, seed=BPS_SEED):
    """(n, 3) points uniform in a ball of `radius`, the same for every call."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * radius * rng.uniform(size=(n, 1)) ** (1 / 3)


def _unit_directions(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def surface_points(geom_type, size, rng, n=SURFACE_SAMPLES, mesh_vertices=None):
    """(n, 3) points on the surface of one geom in its own frame (size: MuJoCo's geom_size)."""
    t, geom_type = mujoco.mjtGeom, mujoco.mjtGeom(int(geom_type))
    if geom_type == t.mjGEOM_SPHERE:
        return _unit_directions(rng, n) * size[0]
    if geom_type == t.mjGEOM_ELLIPSOID:
        return _unit_directions(rng, n) * size[:3]
    if geom_type == t.mjGEOM_BOX:              # a face by its area, then a point on it
        half = np.asarray(size[:3], float)
        axis = rng.choice(3, size=n, p=_face_weights(half))
        points = rng.uniform(-1, 1, size=(n, 3)) * half
        points[np.arange(n), axis] = half[axis] * rng.choice([-1.0, 1.0], size=n)
        return points
    if geom_type in (t.mjGEOM_CAPSULE, t.mjGEOM_CYLINDER):
        radius, half_length = size[0], size[1]
        ends = 4 * np.pi * radius ** 2 if geom_type == t.mjGEOM_CAPSULE else 2 * np.pi * radius ** 2
        side = 2 * np.pi * radius * 2 * half_length
        on_side = rng.uniform(size=n) < side / (side + ends)
        angle = rng.uniform(0, 2 * np.pi, size=n)
        points = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-1, 1, n) * half_length], 1)
        sign = rng.choice([-1.0, 1.0], size=n)
        if geom_type == t.mjGEOM_CAPSULE:      # hemispheres on the ends
            cap = _unit_directions(rng, n) * radius
            cap[:, 2] = np.abs(cap[:, 2]) * sign + sign * half_length
        else:                                  # flat discs on the ends
            r = radius * np.sqrt(rng.uniform(size=n))
            cap = np.stack([r * np.cos(angle), r * np.sin(angle), sign * half_length], 1)
        return np.where(on_side[:, None], points, cap)
    if geom_type == t.mjGEOM_MESH and mesh_vertices is not None:
        return mesh_vertices
    raise ValueError(f"no surface sampling for geom type {geom_type.name}")


def _face_weights(half):
    """Probability of each box axis's pair of faces: their area over the total."""
    area = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    return area / area.sum()


def part_surface(model, body_name, seed=BPS_SEED):
    """(P, 3) points on the collision geoms of body_name's subtree, in that body's frame at the
    model's reference pose (qpos0)."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    root = model.body(body_name).id
    subtree = [b for b in range(model.nbody) if _in_subtree(model, b, root)]
    rng = np.random.default_rng(seed)
    body_pos, body_mat = data.xpos[root], data.xmat[root].reshape(3, 3)
    points = []
    for g in np.flatnonzero(np.isin(model.geom_bodyid, subtree) & ((model.geom_contype | model.geom_conaffinity) > 0)):
        mesh = None
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            m = model.geom_dataid[g]
            mesh = model.mesh_vert[model.mesh_vertadr[m]: model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        local = surface_points(model.geom_type[g], model.geom_size[g], rng, mesh_vertices=mesh)
        world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
        points.append((world - body_pos) @ body_mat)        # into the part's body frame
    if not points:
        raise ValueError(f"body '{body_name}' has no collision geom to encode")
    return np.concatenate(points)


def _in_subtree(model, body, root):
    while body > 0 and body != root:
        body = model.body_parentid[body]
    return body == root


def shape_features(model, body_name):
    """(SHAPE_DIM,) float32: the subtree's mass / MASS_SCALE, then for each basis point its distance
    to the part's surface / BPS_RADIUS."""
    surface = part_surface(model, body_name)
    basis = basis_points()
    distance = np.sqrt(((basis[:, None, :] - surface[None, :, :]) ** 2).sum(-1)).min(1)   # (BPS_POINTS,)
    mass = model.body_subtreemass[model.body(body_name).id]
    return np.concatenate([[mass / MASS_SCALE], distance / BPS_RADIUS]).astype(np.float32)
