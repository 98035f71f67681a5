"""Triangle meshes as walls: topology, sphere-triangle contact, tessellations, and a mesh from an
STL file (the file format itself: :mod:`diffdem.io.stl`).

Contact without double counting. For a sphere centre p, every listed triangle finds its closest
point and the feature it lies on (face, edge or vertex), with the region tests of Ericson
(Real-Time Collision Detection, 5.1.5) written on canonical (low -> high vertex id) edges so that
two triangles sharing an edge decide bit-for-bit alike, and with a small tolerance band so that a
centre exactly above an edge or vertex is classified as that edge/vertex by every triangle that
has it. A contact is kept only when its feature is a local minimum of the distance over the
feature's star, and then only once:

* face: always;
* edge: the other triangle on that edge also finds the same edge (otherwise that triangle is
  strictly nearer and owns the contact); kept by the lower-numbered of the two;
* vertex: every incident edge puts the centre behind the vertex (then every incident triangle
  finds that vertex); kept by the lowest-numbered incident triangle.

On a flat tessellation this gives exactly one contact, equal to the analytic plane's, wherever
the sphere is. In a concave crease two faces may both touch; when their normals differ by less
than ``Mesh.merge_angle`` (30 degrees by default: a tessellated smooth surface such as a bowl)
only the deeper one is kept (:func:`merge_similar_contacts`), so a tessellated concave cylinder
pushes like the analytic one, while a sphere in a real corner keeps one contact per wall.
When a sphere rolls or slides onto the next facet its tangential spring moves with it
(:func:`hand_over_springs`). Both rules are the mesh's bookkeeping of its listed contacts
(:meth:`Mesh.resolve_listed`, the protocol of :mod:`diffdem.walls`). Mesh contacts take the
mesh as locally flat (R = inf in R_eq).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.contact import safe_norm
from diffdem.errors import InputError
from diffdem.frozen import Frozen
from diffdem.io.stl import read_stl
from diffdem.walls import WallContact

#: relative width of the tie band of the region tests (of squared edge lengths / edge lengths)
REGION_TOL = 1e-9
#: a triangle whose area is below this fraction of its longest edge squared is degenerate
DEGENERATE_TOL = 1e-10


@dataclass(frozen=True)
class Topology:
    """Integer connectivity of a mesh (static). T triangles, E edges, V vertices."""

    triangles: Frozen  # (T, 3) vertex ids, counter-clockwise about the face normal
    tri_edges: Frozen  # (T, 3) edge id of local edge k = (v_k, v_{k+1})
    edge_vertices: Frozen  # (E, 2) canonical: low id, high id
    edge_tris: Frozen  # (E, 2) adjacent triangles, -1 if boundary
    vertex_edges: Frozen  # (V, K) incident edges, -1 padded
    vertex_owner: Frozen  # (V,) lowest incident triangle

    @property
    def n_triangles(self) -> int:
        return self.triangles.array.shape[0]


def build_topology(triangles: np.ndarray, n_vertices: int) -> Topology:
    tri = np.asarray(triangles, dtype=np.int64)
    t_count = tri.shape[0]
    local = np.stack([tri, np.roll(tri, -1, axis=1)], axis=-1).reshape(-1, 2)  # (3T, 2)
    canon = np.sort(local, axis=1)
    edges, inverse = np.unique(canon, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    tri_edges = inverse.reshape(t_count, 3)
    owner_tri = np.repeat(np.arange(t_count), 3)
    counts = np.bincount(inverse, minlength=len(edges))
    if counts.max(initial=0) > 2:
        raise InputError(f"mesh is not a manifold surface: an edge is shared by "
                         f"{counts.max()} triangles (at most 2 allowed)")
    order = np.argsort(inverse, kind="stable")
    edge_tris = -np.ones((len(edges), 2), dtype=np.int64)
    first = np.searchsorted(inverse[order], np.arange(len(edges)))
    for slot in range(2):
        pos = first + slot
        ok = (pos < len(order)) & (counts > slot)
        edge_tris[ok, slot] = owner_tri[order[pos[ok]]]
    # incident edges of each vertex
    ev = np.concatenate([edges[:, 0], edges[:, 1]])
    eid = np.concatenate([np.arange(len(edges)), np.arange(len(edges))])
    val = np.bincount(ev, minlength=n_vertices)
    k = max(int(val.max(initial=0)), 1)
    vertex_edges = -np.ones((n_vertices, k), dtype=np.int64)
    o = np.argsort(ev, kind="stable")
    start = np.concatenate([[0], np.cumsum(val)[:-1]])
    rank = np.arange(len(ev)) - start[ev[o]]
    vertex_edges[ev[o], rank] = eid[o]
    vertex_owner = np.full(n_vertices, np.iinfo(np.int64).max)
    np.minimum.at(vertex_owner, tri.reshape(-1), np.repeat(np.arange(t_count), 3))
    i32 = np.int32
    return Topology(Frozen(tri.astype(i32)), Frozen(tri_edges.astype(i32)),
                    Frozen(edges.astype(i32)), Frozen(edge_tris.astype(i32)),
                    Frozen(vertex_edges.astype(i32)),
                    Frozen(np.minimum(vertex_owner, np.iinfo(i32).max).astype(i32)))


def _check_triangles(vertices: np.ndarray, triangles: np.ndarray, source: str = "mesh"):
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise InputError(f"{source}: vertices must be an (V, 3) array, got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise InputError(f"{source}: vertex coordinates must be finite")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
        raise InputError(f"{source}: triangles must be a non-empty (T, 3) array")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise InputError(f"{source}: triangle vertex index out of range")
    p = vertices[triangles]
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2), axis=1)
    bad = np.nonzero(~(area2 > DEGENERATE_TOL * longest**2))[0]
    if len(bad):
        raise InputError(f"{source}: triangle {bad[0]} is degenerate (zero area; "
                         f"{len(bad)} such triangles)")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Mesh:
    """A rigid triangle mesh wall: traced vertex coordinates, static connectivity.

    Contacts come from a sphere-triangle neighbour list (``diffdem.neighbors``), not from all
    particle-triangle combinations: see :meth:`contact_listed`. Wrap in
    :class:`diffdem.walls.Moving` to move it.
    """

    vertices: jnp.ndarray  # (V, 3)
    topology: Topology = field(metadata=dict(static=True))
    #: contacts of one sphere whose normals differ by less than this are one contact (the
    #: deepest kept): a tessellated smooth concave surface must not push twice
    merge_angle: float = field(default=30.0, metadata=dict(static=True))

    @property
    def mesh(self) -> Mesh:
        return self

    def to_body(self, x, t):
        return x

    @staticmethod
    def from_triangles(vertices, triangles, source: str = "mesh") -> Mesh:
        v = np.asarray(vertices, dtype=float)
        tri = np.asarray(triangles, dtype=np.int64)
        _check_triangles(v, tri, source)
        return Mesh(jnp.asarray(v), build_topology(tri, len(v)))

    @staticmethod
    def from_soup(corners, source: str = "mesh", weld_tol: float = 1e-9) -> Mesh:
        """From (T, 3, 3) triangle corner coordinates (an STL's content): coincident corners
        (within ``weld_tol`` times the bounding-box diagonal) are merged into shared vertices."""
        c = np.asarray(corners, dtype=float)
        if c.ndim != 3 or c.shape[1:] != (3, 3) or len(c) == 0:
            raise InputError(f"{source}: expected (T, 3, 3) triangle corners, got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise InputError(f"{source}: vertex coordinates must be finite")
        flat = c.reshape(-1, 3)
        diag = float(np.linalg.norm(flat.max(0) - flat.min(0))) or 1.0
        key = np.round(flat / (weld_tol * diag)).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        return Mesh.from_triangles(flat[first], inverse.reshape(-1, 3), source)

    @property
    def triangle_corners(self):
        return self.vertices[self.topology.triangles.array]

    def contact(self, x, radius, t):
        raise TypeError("a Mesh is evaluated through a neighbour list: give its contacts in "
                        "Layout.wall_pairs (see diffdem.neighbors) and use contact_listed")

    def contact_listed(self, x, radius, triangle, t) -> WallContact:
        """Contacts of spheres ``x`` (F, 3) with listed triangles ``triangle`` (F,) int.

        Entries that are not the counted contact of their feature (see the module docstring),
        and padding entries (triangle < 0), get delta = -1.
        """
        ok = triangle >= 0
        tri = jnp.where(ok, triangle, 0)
        cls = _classify(self.vertices, self.topology, x, tri)
        valid = ok & _counted(self.vertices, self.topology, x, tri, cls)
        gap_vec = x - cls.point
        gap = safe_norm(gap_vec)
        side = jnp.where(jnp.sum(gap_vec * cls.normal, -1) >= 0, 1.0, -1.0)[:, None]
        ok_gap = gap > 0
        n = jnp.where(ok_gap[:, None], gap_vec / jnp.where(ok_gap, gap, 1.0)[:, None],
                      side * cls.normal)
        delta = jnp.where(valid, radius - gap, -1.0)
        return WallContact(delta, n, jnp.zeros_like(x), jnp.full(delta.shape, jnp.inf))

    def resolve_listed(self, wc: WallContact, particle, triangle, n_particles: int, spring):
        """Of the listed contacts (``contact_listed``, lab or body frame alike), keep one per
        smooth surface of each sphere (:func:`merge_similar_contacts`; padding dropped) and
        give a contact that took over from the previous facet that facet's spring
        (:func:`hand_over_springs`)."""
        delta = merge_similar_contacts(jnp.where(triangle >= 0, wc.delta, -1.0), wc.normal,
                                       particle, n_particles, self.merge_angle)
        return wc._replace(delta=delta), hand_over_springs(spring, delta > 0, particle,
                                                           n_particles)

    def near_listed(self, x, radius, triangle):
        """Whether each listed sphere (``x`` (F, 3) body frame, ``radius`` (F,)) is closer than
        its radius to the plane of its triangle and to the ball around the triangle (centred
        on its centroid, through its farthest corner); padding triangle < 0: False. A cheap
        test that every contact :meth:`contact_listed` finds passes (the distance to a
        triangle is at least either distance)."""
        c = self.vertices[jnp.asarray(self.topology.triangles.array)[jnp.maximum(triangle, 0)]]
        n = jnp.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        height = jnp.abs(jnp.sum((x - c[:, 0]) * n, -1)) / safe_norm(n)
        mid = jnp.mean(c, axis=1)
        reach = jnp.max(safe_norm(c - mid[:, None, :]), axis=1)
        return (triangle >= 0) & (height < radius) & (safe_norm(x - mid) < radius + reach)

    def distance_listed(self, x, triangle):
        """Distance from x (F, 3) to listed triangles (no feature rules): for neighbour lists."""
        cls = _classify(self.vertices, self.topology, x, jnp.maximum(triangle, 0))
        return safe_norm(x - cls.point)


def merge_similar_contacts(delta, normal, particle, n_particles: int, merge_angle: float,
                           rounds: int = 3):
    """Keep, per sphere, the deepest contact of each group of nearly parallel normals.

    Overlap-based facet contact double counts in a concave crease that is nearly flat (a
    tessellated bowl): the sphere overlaps both facets by about the same amount. Per sphere,
    the deepest contact leads, contacts whose normal is within ``merge_angle`` degrees of the
    leader's are dropped; repeated ``rounds`` times (a sphere in a real corner keeps one contact
    per wall). Returns the new delta (dropped contacts get -1).
    """
    cos_merge = jnp.cos(jnp.deg2rad(merge_angle))
    idx = jnp.arange(delta.shape[0], dtype=jnp.int32)
    alive = delta > 0
    kept = jnp.zeros_like(alive)
    for _ in range(rounds):
        d = jnp.where(alive, delta, -jnp.inf)
        best = jax.ops.segment_max(d, particle, n_particles)
        cand = alive & (d == best[particle])
        first = jax.ops.segment_min(jnp.where(cand, idx, jnp.iinfo(jnp.int32).max), particle,
                                    n_particles)
        leader = cand & (idx == first[particle])
        lead_n = jax.ops.segment_sum(jnp.where(leader[:, None], normal, 0.0), particle,
                                     n_particles)
        similar = alive & (jnp.sum(normal * lead_n[particle], -1) > cos_merge)
        kept = kept | leader
        alive = alive & ~similar & ~leader
    return jnp.where(kept | alive, delta, -1.0)


def hand_over_springs(spring, touching, particle, n_particles: int):
    """Move a sphere's mesh spring to the next facet when it rolls or slides across facets.

    A sphere crossing from one triangle to its neighbour ends one listed contact and starts
    another in the same step; the surface is the same, so the spring carries over. Rule: if a
    sphere, on this mesh and in this step, loses exactly one contact that had a spring and gains
    exactly one new contact, the new one takes the old spring (the contact law then rotates it
    into the new tangent plane). Anything more ambiguous starts from zero.
    """
    had = jnp.any(spring != 0.0, axis=-1)
    lost = had & ~touching
    new = touching & ~had
    n_lost = jax.ops.segment_sum(lost.astype(jnp.int32), particle, n_particles)
    n_new = jax.ops.segment_sum(new.astype(jnp.int32), particle, n_particles)
    lost_spring = jax.ops.segment_sum(jnp.where(lost[:, None], spring, 0.0), particle,
                                      n_particles)
    take = new & (n_lost[particle] == 1) & (n_new[particle] == 1)
    return jnp.where(take[:, None], lost_spring[particle], spring)


class _Feature:
    def __init__(self, kind, local, point, normal, edge_ids, vertex_ids):
        self.kind = kind  # (F,) 0 face, 1 edge, 2 vertex
        self.local = local  # (F,) local index of the edge/vertex
        self.point = point  # (F, 3) closest point
        self.normal = normal  # (F, 3) unit face normal
        self.edge_ids = edge_ids  # (F, 3)
        self.vertex_ids = vertex_ids  # (F, 3)

    @property
    def feature_id(self):
        e = jnp.take_along_axis(self.edge_ids, self.local[:, None], 1)[:, 0]
        v = jnp.take_along_axis(self.vertex_ids, self.local[:, None], 1)[:, 0]
        return jnp.where(self.kind == 1, e, jnp.where(self.kind == 2, v, -1))


def _edge_slabs(vertices, edge_vertices, edge, p):
    """Slab values of p on canonical edges: (p - lo).(hi - lo), (p - hi).(lo - hi), |hi - lo|^2."""
    lo = vertices[edge_vertices[edge, 0]]
    hi = vertices[edge_vertices[edge, 1]]
    d = hi - lo
    return jnp.sum((p - lo) * d, -1), jnp.sum((p - hi) * (-d), -1), jnp.sum(d * d, -1)


def _classify(vertices, topo: Topology, p, tri) -> _Feature:
    tris = jnp.asarray(topo.triangles.array)
    tri_edges = jnp.asarray(topo.tri_edges.array)
    edge_vertices = jnp.asarray(topo.edge_vertices.array)
    vid = tris[tri]  # (F, 3)
    eid = tri_edges[tri]  # (F, 3)
    pc = vertices[vid]  # (F, 3, 3)
    nt = jnp.cross(pc[:, 1] - pc[:, 0], pc[:, 2] - pc[:, 0])
    nt = nt / safe_norm(nt, keepdims=True)
    pe = p[:, None, :]
    u_lo, u_hi, l2 = _edge_slabs(vertices, edge_vertices, eid, pe)  # (F, 3) each
    tol = REGION_TOL * l2
    lo_is_start = edge_vertices[eid, 0] == vid  # local edge k starts at vertex k
    a, b = pc, jnp.roll(pc, -1, axis=1)
    edge_len = jnp.sqrt(l2)
    s = jnp.sum(jnp.cross(b - a, pe - a) * nt[:, None, :], -1) / edge_len  # > 0 inside
    tol_s = REGION_TOL * edge_len
    slab_from_start = jnp.where(lo_is_start, u_lo, u_hi)  # slab of edge k seen from vertex k
    slab_from_end = jnp.where(lo_is_start, u_hi, u_lo)  # ... seen from vertex k+1
    end_prev = jnp.roll(slab_from_end, 1, axis=1)  # edge k-1 ends at vertex k
    tol_prev = jnp.roll(tol, 1, axis=1)
    in_vertex = (slab_from_start <= tol) & (end_prev <= tol_prev)  # (F, 3)
    in_edge = (s <= tol_s) & (u_lo > tol) & (u_hi > tol)
    in_face = jnp.all(s > tol_s, axis=1)
    any_v, any_e = jnp.any(in_vertex, 1), jnp.any(in_edge, 1)
    t_par = jnp.clip(slab_from_start / l2, 0.0, 1.0)
    edge_pts = a + t_par[..., None] * (b - a)
    # fallback inside the tie band only: the nearest edge point
    near_edge = jnp.argmin(safe_norm(pe - edge_pts), axis=1)
    kind = jnp.where(any_v, 2, jnp.where(any_e, 1, jnp.where(in_face, 0, 1)))
    local = jnp.where(any_v, jnp.argmax(in_vertex, 1),
                      jnp.where(any_e, jnp.argmax(in_edge, 1), near_edge))
    local = jnp.where(kind == 0, 0, local)
    take = local[:, None, None]
    v_pt = jnp.take_along_axis(pc, take, 1)[:, 0]
    e_pt = jnp.take_along_axis(edge_pts, take, 1)[:, 0]
    f_pt = p - jnp.sum((p - pc[:, 0]) * nt, -1, keepdims=True) * nt
    point = jnp.where((kind == 2)[:, None], v_pt, jnp.where((kind == 1)[:, None], e_pt, f_pt))
    return _Feature(kind, local, point, nt, eid, vid)


def _counted(vertices, topo: Topology, p, tri, cls: _Feature):
    edge_tris = jnp.asarray(topo.edge_tris.array)
    edge_vertices = jnp.asarray(topo.edge_vertices.array)
    vertex_edges = jnp.asarray(topo.vertex_edges.array)
    vertex_owner = jnp.asarray(topo.vertex_owner.array)
    fid = jnp.maximum(cls.feature_id, 0)
    # edges: the neighbour across the edge must find the same edge; lower index keeps it
    adj = edge_tris[fid]  # (F, 2) (meaningful for edges)
    other = jnp.where(adj[:, 0] == tri, adj[:, 1], adj[:, 0])
    boundary = other < 0
    ocls = _classify(vertices, topo, p, jnp.maximum(other, 0))
    same = (ocls.kind == 1) & (ocls.feature_id == fid)
    edge_ok = boundary | (same & (tri < other))
    # vertices: every incident edge puts p behind the vertex; lowest incident triangle keeps it
    inc = vertex_edges[fid]  # (F, K)
    u_lo, u_hi, l2 = _edge_slabs(vertices, edge_vertices, jnp.maximum(inc, 0), p[:, None, :])
    from_v = jnp.where(edge_vertices[jnp.maximum(inc, 0), 0] == fid[:, None], u_lo, u_hi)
    behind = (from_v <= REGION_TOL * l2) | (inc < 0)
    vertex_ok = jnp.all(behind, axis=1) & (vertex_owner[fid] == tri)
    return jnp.where(cls.kind == 0, True, jnp.where(cls.kind == 1, edge_ok, vertex_ok))


# ---------------------------------------------------------------------------------------------
# STL


def load_stl(path, scale: float = 1.0) -> Mesh:
    """A mesh wall from an ASCII or binary STL file (coordinates times ``scale``, e.g. 1e-3 for
    mm; the file is read by :func:`diffdem.io.stl.read_stl`, its corners welded by
    :meth:`Mesh.from_soup`).

    Raises InputError naming the file if it is not a readable STL or has degenerate triangles.
    """
    return Mesh.from_soup(read_stl(path) * scale, source=str(path))


# ---------------------------------------------------------------------------------------------
# tessellations of the analytic walls


def rectangle(lo, hi, nx: int, ny: int, z: float = 0.0, jitter: float = 0.0, seed: int = 0,
              diagonals: str = "alternate") -> Mesh:
    """A flat rectangle [lo, hi] in the plane z = const, normal +z, nx*ny cells of two triangles
    (``diagonals="alternate"`` mixes both diagonal directions so that vertices of valence 4 and
    8 both occur)."""
    xs = np.linspace(lo[0], hi[0], nx + 1)
    ys = np.linspace(lo[1], hi[1], ny + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    if jitter:
        rng = np.random.default_rng(seed)
        inner = np.ones((nx + 1, ny + 1), bool)
        inner[[0, -1], :] = inner[:, [0, -1]] = False
        h = min((hi[0] - lo[0]) / nx, (hi[1] - lo[1]) / ny)
        v[inner.ravel(), :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) * h
    tris = []
    for i in range(nx):
        for j in range(ny):
            a, b = i * (ny + 1) + j, (i + 1) * (ny + 1) + j
            c, d = b + 1, a + 1
            if diagonals == "alternate" and (i + j) % 2:
                tris += [(a, b, d), (b, c, d)]
            else:
                tris += [(a, b, c), (a, c, d)]
    return Mesh.from_triangles(v, np.array(tris))


def cylinder_mesh(radius: float, lower: float, upper: float, segments: int, rings: int = 1,
                  inside: bool = True, cap_lower: bool = False, cap_upper: bool = False,
                  center=(0.0, 0.0, 0.0)) -> Mesh:
    """A z-aligned cylinder of ``segments`` flat sides with vertices ON the circle (the flats lie
    inside it by at most R (1 - cos(pi/segments))); optional flat end caps (triangle fans).
    Normals face the axis if ``inside`` (a bowl) and away from it otherwise (a rod); only the
    winding depends on this since contacts are two-sided."""
    ang = 2 * np.pi * np.arange(segments) / segments
    zs = np.linspace(lower, upper, rings + 1)
    cx, cy, cz = center
    v = [(cx + radius * np.cos(a), cy + radius * np.sin(a), cz + z) for z in zs for a in ang]
    tris = []
    for r in range(rings):
        for k in range(segments):
            a, b = r * segments + k, r * segments + (k + 1) % segments
            c, d = b + segments, a + segments
            tris += [(a, b, c), (a, c, d)]
    for cap, z, up in ((cap_lower, lower, False), (cap_upper, upper, True)):
        if cap:
            ring0 = 0 if not up else rings * segments
            v.append((cx, cy, cz + z))
            centre = len(v) - 1
            for k in range(segments):
                a, b = ring0 + k, ring0 + (k + 1) % segments
                tris.append((centre, a, b) if not up else (centre, b, a))
    tris = np.array(tris)
    if inside:
        tris = tris[:, ::-1]
    return Mesh.from_triangles(np.array(v), tris)
