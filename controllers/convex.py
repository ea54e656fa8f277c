"""Distance geometry between the payload ring and a convex obstacle.

The paper's barrier (18) is written for a disc: h_m = |p_lambda*_m - p_o_m| - R_o
at the lambda*-point, the point of the payload polygon closest to the
centre. This module gives the same quantities for any convex obstacle, so one
row family of the QP serves discs, boxes and polygons.

**Obstacle.** A :class:`ConvexObstacle` is a *core* B, either a strictly
convex polygon (K >= 3 vertices, counter-clockwise) or a point (K = 1),
inflated by a radius r >= 0: O = B + disc(r) (Minkowski sum). A disc is a
point with a radius; a safety margin is a radius added to any obstacle
(:meth:`ConvexObstacle.inflated`), which rounds a box's corners.

**Signed distance.** For the filled payload polygon A (the ring of UAV
positions p_k, (4, 2), or a single hardpoint) the Minkowski difference
M = B - A = {y - x : y in B, x in A} is convex, and

    h = sd(0, M) - r

where sd(0, M) is the signed distance from the origin to M: the distance
between A and B when they are disjoint, minus the penetration depth (the
shortest translation of A that separates them) when they overlap; inside M
it is minus the distance to the nearest edge line, which is the separating
axis theorem: the depth is the smallest overlap of the projections of A and
B on an edge normal of either polygon. So h > 0 is clearance, h < 0 depth.

**Witnesses and the derivative.** Let z* be the point of the boundary of M
closest to the origin and n its outward unit normal (from the obstacle to
the payload), so z* = -(h + r) n. The contact set is every pair (x, y),
x in A, y in B, with y - x = z*; x = sum_k lambda_k p_k with convex
weights lambda over the UAVs (two non-zero on an edge, one at a vertex).
Under p_dot = u, with u_lambda = sum_k lambda_k u_k, the one-sided
directional derivative is

    dh/dt = min over the contact set of n . u_lambda.

For disjoint sets this is Danskin's theorem (h is a minimum over x and y of
|x - y| - r, and n . u_lambda is the derivative of one term); for overlapping
sets the boundary point of M moves with -u_lambda at the foot point, and the
same minimum holds on parallel edges (checked by finite differences in
tests/test_convex.py). The contact set is one point (vertex-edge,
edge-vertex, vertex-vertex), or, when a payload edge and an obstacle edge
are parallel and face each other, a segment of the payload edge; n .
u_lambda is affine along it, so its minimum is at one of the two ends.
Each end is returned as a :class:`Witness` (weights, point, normal). One QP
row per witness,

    -n . u_lambda <= alpha(h),

then holds exactly when dh/dt >= -alpha(h): the rows keep dh/dt right
on parallel contacts, where a single lambda*-point would not.

Edges are treated as parallel when the sine of their angle is at most
PARALLEL_TOL; below that, which end is nearer is decided by rounding,
and any finite step sees the segment. Two exceptions, both on the set
h = 0 or h < 0 only: the origin exactly at a vertex of M (vertex-vertex
touching), where n is any normal of a cone and the returned one gives a
conservative row, and equally deep overlaps along two axes (the first is
returned).

**The second row.** The QP has two rows per obstacle. On parallel edges
they are the contact segment's two ends. A single-point contact needs one
row for dh/dt, and the second holds the *next-nearest feature*, chosen so
that the closest pair cannot jump to an unconstrained feature between two
samples. Why such a jump happens: a payload edge E_A and an obstacle edge
E_B that nearly face each other (angle theta) have, at theta = 0, a contact
segment (the overlap of their projections on the tangent); slightly off
parallel the closest pair is one end of it and the other end is only
~ |segment| sin(theta) farther. When the edges turn through parallel the
closest pair jumps to that other end, whose distance dh/dt never saw: a
one-witness row keeps the first end away while the second closes in at up
to |u| (measured: h = 0 reached in the campaign at seed 2, held only by
the input certificate of :mod:`controllers.sampled_data`). The second row
is that other end (:func:`_next_feature`): for each side s = +-1 along the
tangent t = (-n_y, n_x), take the edge of each polygon that leaves its
witness point towards s t (a vertex's edge at the least angle to s t; an
edge witness's own edge, angle 0), pick the side whose two edges make the
smaller angle (the pair that turns parallel first), and of their two far
ends the one nearer along s t. Its distance is exact:

- a payload vertex p_k' (payload vertex k vs obstacle edge: the adjacent
  vertex on the nearly parallel edge; or where the payload edge ends
  first): h_2 = sd(p_k', B) - r [m], witness weight 1 on UAV k', n_2 the
  outward normal of B at the nearest point (dh_2/dt = n_2 . u_k');
- a core vertex v' (payload edge vs obstacle vertex v: the adjacent core
  vertex on the nearly parallel edge; or where the obstacle edge ends
  first): h_2 = sd(v', A) - r [m], witness the nearest ring point lambda_2
  (two adjacent UAVs), n_2 from v' to it (dh_2/dt = n_2 . u_lambda_2).

Vertex-vertex contacts take both candidates per side the same way. Each is
the signed distance of a *sub-feature* of one polygon (a point of A against
B, or a point of B against A), so h_2 >= h always and every state with
h >= 0 meets its row; and each is a barrier on its own (it keeps that point
outside the other set), so the row can only add safety. With both ends of
the nearly parallel pair held, the feature that becomes nearest when the
edges turn through parallel is already kept >= 0 by its own row: h =
min(h_1, h_2, ...) stays continuous and dh/dt >= min of the two rows. A
disc core (strictly convex) has no such jump; its second row repeats the
first. :attr:`Contact.next_feature` and :func:`ring_rows_floats` give it.

**Two implementations.** :func:`ring_distances` and :func:`ring_contact`
(numpy) test every vertex of each polygon against every edge of the other
and take the depth from the separating axes; :func:`ring_contact_floats`
(Python floats, for the QP's per-step assembly, see
``CbfQp._assemble``) walks the edges of M in angular order, and
:func:`ring_rows_floats` adds the second row. The closest pair's features
come out of each path's own search; the choice of the second feature from
them (:func:`_next_feature`, a few float operations) is shared, and its
distance is computed separately in each (numpy enumeration, float
point-polygon walk). They are tested against each other and against brute
force.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

PARALLEL_TOL = 1e-9
"""sin of the angle below which a payload edge and an obstacle edge count as
parallel, and their contact as a segment with two witnesses [-]. At 1e-9 the
distances of the segment's two ends differ by less than 1e-9 x the edge
length, while rounding of ~10 m coordinates (1e-15 m) decides nothing."""

COLLINEAR_TOL = 1e-9
"""sin of the turn below which three consecutive obstacle vertices count as
collinear; such polygons are refused [-]."""

AREA_TOL = 1e-12
"""|area| <= AREA_TOL x (bounding-box diagonal)^2 gives a vertex list no
orientation of its own (a symmetric bow-tie); its turns decide, and the
list is refused as not convex [-]."""

_UNIT_X = (1.0, 0.0)  # normal of coincident points (any direction is a normal)


class PolygonError(ValueError):
    """Invalid obstacle polygon; ``str(err)`` is one line without a key."""


# ---------------------------------------------------------------- the obstacle


@dataclass(frozen=True)
class ConvexObstacle:
    """A convex obstacle in the plane: a core polygon or point, inflated by a radius.

    Attributes:
        vertices: Core vertices [m], counter-clockwise: K >= 3 for a strictly
            convex polygon (no three consecutive vertices collinear), K = 1
            for a point (the obstacle is then a disc of ``radius``).
        radius: r >= 0 [m]; the obstacle is {q : dist(q, core) <= r}.

    Built by :func:`convex_polygon` (either orientation) or :func:`disc`;
    direct construction checks the same rules and requires counter-clockwise
    order. Raises :class:`PolygonError`.
    """

    vertices: tuple[tuple[float, float], ...]
    radius: float = 0.0
    # Float copies for the float path, from the lowest vertex (least y, then
    # least x), where the angular walk of M starts: vertices and edges [m].
    _fx: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())
    _fy: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())
    _fex: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())
    _fey: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())
    _flen: tuple[float, ...] = field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2:
            raise PolygonError(f"expected [x, y] vertices, got shape {v.shape}")
        _check_vertices(v, require_ccw=True)
        vertices = tuple((float(x), float(y)) for x, y in v.tolist())
        radius = float(self.radius)
        if not (math.isfinite(radius) and radius >= 0.0):
            raise PolygonError(f"radius must be finite and >= 0, got {self.radius!r}")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "radius", radius)
        k = len(vertices)
        low = min(range(k), key=lambda i: (vertices[i][1], vertices[i][0]))
        walk = [vertices[(low + i) % k] for i in range(k)]
        fx = tuple(v[0] for v in walk)
        fy = tuple(v[1] for v in walk)
        object.__setattr__(self, "_fx", fx)
        object.__setattr__(self, "_fy", fy)
        if k >= 3:
            object.__setattr__(self, "_fex", tuple(fx[(i + 1) % k] - fx[i] for i in range(k)))
            object.__setattr__(self, "_fey", tuple(fy[(i + 1) % k] - fy[i] for i in range(k)))
            object.__setattr__(self, "_flen", tuple(math.hypot(ex, ey) for ex, ey
                                                    in zip(self._fex, self._fey)))

    @property
    def array(self) -> np.ndarray:
        """Core vertices as a fresh (K, 2) array [m], counter-clockwise."""
        return np.array(self.vertices, dtype=float)

    @property
    def is_disc(self) -> bool:
        """True when the core is a point."""
        return len(self.vertices) == 1

    def inflated(self, margin: float) -> ConvexObstacle:
        """The same core with ``radius + margin`` [m] (a safety margin)."""
        return ConvexObstacle(self.vertices, self.radius + margin)


def convex_polygon(vertices: Sequence[Sequence[float]] | np.ndarray,
                   radius: float = 0.0) -> ConvexObstacle:
    """A polygon obstacle from K >= 3 vertices in either orientation [m].

    Clockwise input is reversed (vertex 0 stays first). Refused with
    :class:`PolygonError`: wrong shape, non-finite values, fewer than 3 or
    coincident vertices, zero area, three consecutive collinear vertices,
    a reflex turn, a boundary that winds more than once (self-intersecting).
    """
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise PolygonError(f"expected K >= 3 [x, y] vertices, got shape {v.shape}")
    area = _check_vertices(v, require_ccw=False)
    if area < 0:
        v = np.concatenate([v[:1], v[:0:-1]])
    return ConvexObstacle(tuple(map(tuple, v.tolist())), radius)


def disc(center: Sequence[float], radius: float) -> ConvexObstacle:
    """A disc obstacle: the point ``center`` (2,) [m] inflated by ``radius`` [m]."""
    return ConvexObstacle(((float(center[0]), float(center[1])),), radius)


def polygon_area(vertices: np.ndarray) -> float:
    """Signed (shoelace) area of a closed polygon (K, 2) [m^2]; > 0 counter-clockwise."""
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _check_vertices(v: np.ndarray, require_ccw: bool) -> float:
    """Raise PolygonError unless v (K, 2) is a point or a strictly convex
    polygon; returns its signed area [m^2]."""
    k = v.shape[0]
    if k != 1 and k < 3:
        raise PolygonError(f"need 1 vertex (a point) or >= 3 (a polygon), got {k}")
    if not np.all(np.isfinite(v)):
        raise PolygonError(f"vertices must be finite, got {v.tolist()}")
    if k == 1:
        return 0.0
    for i in range(k):
        for j in range(i + 1, k):
            if v[i, 0] == v[j, 0] and v[i, 1] == v[j, 1]:
                raise PolygonError(f"vertices {i} and {j} coincide at {v[i].tolist()}")
    edges = np.roll(v, -1, axis=0) - v  # edge i runs from vertex i to i + 1
    nxt = np.roll(edges, -1, axis=0)  # the edge leaving vertex i + 1
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]  # the turn at vertex i + 1
    flat = np.abs(cross) <= COLLINEAR_TOL * np.linalg.norm(edges, axis=1) * np.linalg.norm(
        nxt, axis=1)
    if flat.all():
        raise PolygonError("vertices are collinear (zero area)")
    for i in np.flatnonzero(flat):
        raise PolygonError(f"vertices {i}, {(i + 1) % k}, {(i + 2) % k} are collinear")
    area = polygon_area(v)
    scale = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    # Orientation: the area's sign, or (a bow-tie has none) the turns' majority.
    sign = np.sign(area) if abs(area) > AREA_TOL * scale * scale else np.sign(cross.sum())
    sign = sign if sign != 0 else np.sign(cross[0])
    for i in range(k):
        if sign * cross[i] < 0:
            raise PolygonError(f"not convex: the boundary turns the other way at vertex "
                               f"{(i + 1) % k}")
    # All turns agree, yet the boundary may still wind twice (a pentagram).
    turning = np.arctan2(sign * cross, (edges * nxt).sum(axis=1)).sum()
    winding = int(round(turning / (2.0 * math.pi)))
    if winding != 1:
        raise PolygonError(f"self-intersecting: the boundary winds {winding} times around "
                           "its interior")
    if require_ccw and area < 0:
        raise PolygonError("vertices must be counter-clockwise (convex_polygon() takes "
                           "either orientation)")
    return area


# ---------------------------------------------------------------- results


class Witness(NamedTuple):
    """One end of the contact set between the payload and an obstacle.

    Attributes:
        weights: lambda, convex weights over the four UAVs, shape (4,);
            one non-zero at a vertex, two (adjacent UAVs) on an edge.
        point: payload point sum_k lambda_k p_k, shape (2,) [m].
        obstacle_point: the matching point of the core, shape (2,) [m];
            point - obstacle_point = (h + r) n.
        normal: n, unit, shape (2,), from the obstacle towards the payload;
            dh/dt >= n . sum_k lambda_k u_k with equality at the minimising
            witness.
    """

    weights: np.ndarray
    point: np.ndarray
    obstacle_point: np.ndarray
    normal: np.ndarray


class Contact(NamedTuple):
    """Signed distance, its witnesses, and the next-nearest feature.

    Attributes:
        distance: h [m]: clearance between the payload polygon (or a vehicle
            disc) and the obstacle; negative is penetration depth.
        witnesses: one, or two on parallel edges (the ends of the contact
            segment); all share the normal.
        next_feature: for a single-point contact of the ring with a polygon
            core (:func:`ring_contact` only), the sub-feature the second QP
            row holds (see "The second row" in the module docstring): a
            Contact whose distance h_2 >= h [m] is that of one payload
            vertex to the obstacle, or of one core vertex (inflated by r)
            to the ring, with its one witness. None otherwise.
    """

    distance: float
    witnesses: tuple[Witness, ...]
    next_feature: Contact | None = None

    @property
    def rows(self) -> tuple[tuple[float, Witness], tuple[float, Witness]]:
        """The two QP rows (h_i [m], witness_i): the contact segment's two ends
        on parallel edges, else the witness and the next feature (or the
        witness twice when there is none)."""
        first = (self.distance, self.witnesses[0])
        if len(self.witnesses) > 1:
            return first, (self.distance, self.witnesses[1])
        if self.next_feature is not None:
            return first, (self.next_feature.distance, self.next_feature.witnesses[0])
        return first, first


# ---------------------------------------------------------------- numpy path


def _edge_ends(v: np.ndarray) -> np.ndarray:
    """Each vertex's successor along the boundary, (..., N, 2); a point's is itself."""
    return np.roll(v, -1, axis=-2)


def _point_segment(q: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clamped projection of points q on segments s0-s1 (broadcast, (..., 2)) [m].

    Returns:
        t in [0, 1] along each segment, (...), and the squared distance (...) [m^2].
        A degenerate segment (s0 = s1, a point) gives t = 0.
    """
    e = s1 - s0
    e2 = (e * e).sum(-1)
    t = np.clip(((q - s0) * e).sum(-1) / np.where(e2 > 0, e2, 1.0), 0.0, 1.0)
    off = s0 + t[..., None] * e - q
    return t, (off * off).sum(-1)


def _outward_normals(v: np.ndarray) -> np.ndarray:
    """Unit outward edge normals of convex polygons v (T, N, 2) in either orientation."""
    e = _edge_ends(v) - v
    x, y = v[..., 0], v[..., 1]
    area2 = (x * np.roll(y, -1, axis=-1) - y * np.roll(x, -1, axis=-1)).sum(-1)  # (T,)
    sign = np.where(area2 >= 0, 1.0, -1.0)[..., None]
    normal = np.stack([sign * e[..., 1], -sign * e[..., 0]], axis=-1)
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


class _Pairs(NamedTuple):
    """All candidate closest pairs of T configurations (see :func:`_pairs`)."""

    vertex_edge_t: np.ndarray  # (T, NA, K): A vertex i on B edge j
    vertex_edge_d2: np.ndarray
    edge_vertex_t: np.ndarray  # (T, NA, K): B vertex j on A edge i
    edge_vertex_d2: np.ndarray
    separation: np.ndarray  # (T, NA + K): overlap along each axis (A normals, then B's)
    axes: np.ndarray  # (T, NA + K, 2): n for each axis (obstacle -> payload)
    core_distance: np.ndarray  # (T,): sd(0, M) [m]


def _pairs(a: np.ndarray, b: np.ndarray) -> _Pairs:
    """Signed distance of the cores by brute enumeration (numpy).

    Disjoint: the least of every vertex-to-edge distance in both directions
    (a closest pair of convex polygons always has a vertex on one side).
    Overlapping: the largest separation over the edge normals of both,
    which is <= 0 exactly when they overlap (separating axis theorem).

    Args:
        a: payload polygons (T, NA, 2), NA = 4 (a ring, either orientation)
            or 1 (a point) [m]. b: the core (K, 2), counter-clockwise [m].
    """
    t_count, na = a.shape[0], a.shape[1]
    k = b.shape[0]
    b_next = _edge_ends(b)
    a_next = _edge_ends(a)
    ve_t, ve_d2 = _point_segment(a[:, :, None, :], b[None, None, :, :], b_next[None, None])
    ev_t, ev_d2 = _point_segment(b[None, None, :, :], a[:, :, None, :], a_next[:, :, None, :])
    axes, separation = [], []
    if na >= 3:
        mu = _outward_normals(a)  # (T, NA, 2)
        # Along -mu_i (from B to A): min_j mu_i . (b_j - a_i).
        sep = np.einsum("tic,tijc->tij", mu, b[None, None, :, :] - a[:, :, None, :]).min(axis=2)
        axes.append(-mu)
        separation.append(sep)
    if k >= 3:
        nu = _outward_normals(b[None])[0]  # (K, 2)
        # Along nu_j: min_i nu_j . (a_i - b_j).
        sep = np.einsum("jc,tijc->tij", nu, a[:, :, None, :] - b[None, None, :, :]).min(axis=1)
        axes.append(np.broadcast_to(nu, (t_count, k, 2)))
        separation.append(sep)
    if separation:
        separation_all = np.concatenate(separation, axis=1)
        axes_all = np.concatenate(axes, axis=1)
        best_sep = separation_all.max(axis=1)
    else:  # two points: they never overlap with positive depth
        separation_all = np.zeros((t_count, 0))
        axes_all = np.zeros((t_count, 0, 2))
        best_sep = np.full(t_count, np.inf)
    d2 = np.minimum(ve_d2.reshape(t_count, -1).min(axis=1), ev_d2.reshape(t_count, -1).min(axis=1))
    core = np.where(best_sep > 0, np.sqrt(d2), best_sep)
    return _Pairs(ve_t, ve_d2, ev_t, ev_d2, separation_all, axes_all, core)


def ring_distances(p: np.ndarray, obstacle: ConvexObstacle) -> np.ndarray:
    """Signed payload-obstacle distance h at every sample (numpy).

    Args:
        p: UAV positions (T, 4, 2) [m], each a convex ring.
    Returns:
        (T,) [m]; negative is penetration depth.
    """
    p = np.asarray(p, dtype=float)
    return _pairs(p, obstacle.array).core_distance - obstacle.radius


def point_distances(q: np.ndarray, obstacle: ConvexObstacle) -> np.ndarray:
    """Signed distance from points to the obstacle: sd(q, core) - r.

    Args:
        q: points (..., 2) [m].
    Returns:
        (...) [m]; negative inside the obstacle.
    """
    q = np.asarray(q, dtype=float)
    b = obstacle.array
    if b.shape[0] == 1:  # a disc: _pairs' floats, without its segment machinery
        # Both of _pairs' candidates are the vertex offset b0 - q (the clamped
        # projection on a zero-length segment is its end), squared and summed
        # over the last axis as _point_segment sums it; no separating axes.
        offset = q.reshape(-1, 2) - b[0]
        return np.sqrt((offset * offset).sum(-1)).reshape(q.shape[:-1]) - obstacle.radius
    core = _pairs(q.reshape(-1, 1, 2), b).core_distance
    return core.reshape(q.shape[:-1]) - obstacle.radius


def vehicle_distances(p: np.ndarray, obstacle: ConvexObstacle,
                      vehicle_radius: float) -> np.ndarray:
    """Signed distance between each vehicle disc (radius r_v around p_k) and the obstacle.

    Args:
        p: UAV positions (T, 4, 2) [m]. vehicle_radius: r_v [m].
    Returns:
        (T, 4) [m]: sd(p_k, core) - r - r_v.
    """
    return point_distances(p, obstacle) - vehicle_radius


def ring_contact(p: np.ndarray, obstacle: ConvexObstacle) -> Contact:
    """h, its witnesses and the next-nearest feature for one ring (numpy; see
    the module docstring).

    Args:
        p: UAV positions (4, 2) [m], a convex ring in either orientation.
    Returns:
        The :class:`Contact`; ``next_feature`` is set when the contact is a
        single point and the core is a polygon.
    """
    p = np.asarray(p, dtype=float)
    contact, features = _contact_features(p, obstacle, range(4))
    if len(contact.witnesses) != 1 or obstacle.is_disc:
        return contact
    w = contact.witnesses[0]
    b = obstacle.array
    on_payload, index = _next_feature(
        p[:, 0].tolist(), p[:, 1].tolist(), features[0], b[:, 0].tolist(), b[:, 1].tolist(),
        features[1], float(w.point[0]), float(w.point[1]), float(w.obstacle_point[0]),
        float(w.obstacle_point[1]), float(w.normal[0]), float(w.normal[1]))
    if on_payload:  # payload vertex `index` against the obstacle
        sub = _contact(p[index:index + 1], obstacle, (index,))
    else:  # core vertex `index` (a disc of the obstacle's radius) against the ring
        sub = _contact(p, ConvexObstacle((tuple(b[index].tolist()),), obstacle.radius), range(4))
    return contact._replace(next_feature=Contact(sub.distance, sub.witnesses[:1]))


def vehicle_contacts(p: np.ndarray, obstacle: ConvexObstacle,
                     vehicle_radius: float) -> tuple[Contact, ...]:
    """Per vehicle k: h_k = sd(p_k, core) - r - r_v and its witness (weight 1 on UAV k).

    Args:
        p: UAV positions (4, 2) [m]. vehicle_radius: r_v [m].
    """
    p = np.asarray(p, dtype=float)
    contacts = []
    for k in range(4):
        c = _contact(p[k:k + 1], obstacle, (k,))
        contacts.append(Contact(c.distance - vehicle_radius, c.witnesses))
    return tuple(contacts)


def _contact(a: np.ndarray, obstacle: ConvexObstacle, uav: Sequence[int]) -> Contact:
    """Contact of one payload polygon a (NA, 2) whose vertex i is UAV uav[i]."""
    return _contact_features(a, obstacle, uav)[0]


def _contact_features(a: np.ndarray, obstacle: ConvexObstacle, uav: Sequence[int]
                      ) -> tuple[Contact, tuple[tuple[int, int], tuple[int, int]]]:
    """:func:`_contact`, and the features of the closest pair: (payload, core),
    each (i, i) for vertex i or (i, i + 1) for the edge between them (local
    indices of a and of the core)."""
    b = obstacle.array
    pairs = _pairs(a[None], b)
    core = float(pairs.core_distance[0])
    na, k = a.shape[0], b.shape[0]
    if core > 0 or pairs.separation.shape[1] == 0:
        # Disjoint (or two points): the nearest vertex-edge pair.
        ve, ev = pairs.vertex_edge_d2[0], pairs.edge_vertex_d2[0]
        if ve.min() <= ev.min():
            i, j = (int(v) for v in np.unravel_index(int(ve.argmin()), ve.shape))
            t = float(pairs.vertex_edge_t[0][i, j])
            x = a[i]
            y = b[j] + t * (b[(j + 1) % k] - b[j])
            interior = 0.0 < t < 1.0
            n = _outward_normals(b[None])[0][j] if interior and k >= 3 else None
            payload = (i, i)
            obstacle_feature = (j, (j + 1) % k) if interior else ((j, j) if t <= 0.0 else
                                                                  ((j + 1) % k,) * 2)
        else:
            i, j = (int(v) for v in np.unravel_index(int(ev.argmin()), ev.shape))
            t = float(pairs.edge_vertex_t[0][i, j])
            x = a[i] + t * (a[(i + 1) % na] - a[i])
            y = b[j]
            interior = 0.0 < t < 1.0
            n = -_outward_normals(a[None])[0][i] if interior and na >= 3 else None
            payload = (i, (i + 1) % na) if interior else ((i, i) if t <= 0.0 else
                                                           ((i + 1) % na,) * 2)
            obstacle_feature = (j, j)
        if n is None:
            gap = x - y
            length = float(np.linalg.norm(gap))
            n = gap / length if length > 0 else np.array(_UNIT_X)
        z = y - x
    else:
        # Overlap or touching: the axis of least depth, the deepest support point.
        axis = int(pairs.separation[0].argmax())
        n = pairs.axes[0][axis]
        payload_axes = na if na >= 3 else 0
        if axis < payload_axes:  # a payload edge's axis
            j = int((b @ n).argmax())  # the obstacle vertex deepest past that edge
            y = b[j]
            x = y + core * n
            payload, obstacle_feature = (axis, (axis + 1) % na), (j, j)
        else:
            i = int((a @ n).argmin())
            x = a[i]
            y = x - core * n
            j = axis - payload_axes
            payload, obstacle_feature = (i, i), (j, (j + 1) % k)
        z = y - x
    witnesses = _witnesses(a, b, n, z, uav)
    return Contact(core - obstacle.radius, witnesses), (payload, obstacle_feature)


def _support_face(v: np.ndarray, direction: np.ndarray) -> list[int]:
    """Vertices of v (N, 2) that minimise direction . v: one, or the two ends
    of an edge within PARALLEL_TOL of perpendicular to ``direction``."""
    proj = v @ direction
    best = int(proj.argmin())
    face = [best]
    n = v.shape[0]
    if n >= 3:
        for other in ((best - 1) % n, (best + 1) % n):
            gap = float(np.linalg.norm(v[other] - v[best]))
            if proj[other] - proj[best] <= PARALLEL_TOL * gap:
                face.append(other)
    return face


def _witnesses(a: np.ndarray, b: np.ndarray, n: np.ndarray, z: np.ndarray,
               uav: Sequence[int]) -> tuple[Witness, ...]:
    """The ends of the contact set {x in A's face : x + z in B's face}."""
    face_a = _support_face(a, n)  # payload points nearest the obstacle along n
    face_b = _support_face(b, -n)  # obstacle points nearest the payload
    tangent = np.array([-n[1], n[0]])

    def witness(weights_local: dict[int, float]) -> Witness:
        w = np.zeros(4)
        for i, value in weights_local.items():
            w[uav[i]] += value
        point = sum(value * a[i] for i, value in weights_local.items())
        return Witness(w, point, point + z, n.copy())

    if len(face_a) == 1:
        return (witness({face_a[0]: 1.0}),)
    i0, i1 = face_a[0], face_a[1]
    s0, s1 = float(tangent @ a[i0]), float(tangent @ a[i1])
    shifted = [float(tangent @ (b[j] - z)) for j in face_b]  # obstacle face, in A's frame
    lo = max(min(s0, s1), min(shifted))
    hi = min(max(s0, s1), max(shifted))
    if hi < lo:  # the faces meet in one point (up to rounding)
        lo = hi = 0.5 * (lo + hi)
    ends = (lo, hi) if hi - lo > PARALLEL_TOL * abs(s1 - s0) else (0.5 * (lo + hi),)
    result = []
    for s in ends:
        tau = min(max((s - s0) / (s1 - s0), 0.0), 1.0)
        result.append(witness({i0: 1.0 - tau, i1: tau}))
    return tuple(result)


# ---------------------------------------------------------------- float path


FloatWitness = tuple[float, float, float, float, float, float, float, float]
"""(lambda_1, lambda_2, lambda_3, lambda_4, p_x, p_y, n_x, n_y) of a witness."""


def ring_contact_floats(points: Sequence[Sequence[float]], obstacle: ConvexObstacle
                        ) -> tuple[float, tuple[FloatWitness, ...]]:
    """:func:`ring_contact` in Python floats, for the QP's per-step assembly.

    A disc (a point core) is measured against the ring's four edges. A
    polygon core walks the edges of M = B - A in angular order (the
    Minkowski sum of B and the reflected ring, merged from the lowest vertex
    of each) and measures the origin against each edge as it is produced:
    outside some edge line, h + r is the distance to the nearest edge;
    inside all of them, minus the distance to the nearest edge line. Each
    edge of M remembers which features made it (a B edge and a payload
    vertex, a payload edge and a B vertex, or a parallel pair merged into
    one edge, whose contact is a segment), so the witnesses come out of the
    same pass. No numpy call: 4 + K edges of a few float operations each.

    Args:
        points: the ring p_1..p_4 as four (x, y) pairs [m] (``p.tolist()``),
            convex, either orientation; not checked (the shape barrier keeps
            it convex).
    Returns:
        (h [m], witnesses), one or two FloatWitness tuples.
    """
    uav, xs, ys = _ccw(points)
    if obstacle.is_disc:
        return _vertex_ring(uav, xs, ys, obstacle._fx[0], obstacle._fy[0], obstacle.radius)
    h, witnesses, _ = _polygon_ring(uav, xs, ys, obstacle)
    return h, witnesses


FloatRow = tuple[float, FloatWitness]
"""(h_i [m], witness_i) of one QP row."""


def ring_rows_floats(points: Sequence[Sequence[float]], obstacle: ConvexObstacle
                     ) -> tuple[FloatRow, FloatRow]:
    """The two QP rows of an obstacle (:attr:`Contact.rows`), in Python floats.

    The first row is the witness of :func:`ring_contact_floats` at h. The
    second is the contact segment's other end on parallel edges (at h), or
    for a single-point contact with a polygon core the next-nearest feature
    (:func:`_next_feature`) at its own distance h_2 >= h: a payload vertex
    against the core (:func:`_point_polygon`) or a core vertex against the
    ring; a disc core repeats the first row. About twice the cost of
    :func:`ring_contact_floats` (one more point-polygon distance).

    Args:
        points: the ring as four (x, y) pairs [m], either orientation.
    Returns:
        ((h, witness), (h_2, witness_2)).
    """
    uav, xs, ys = _ccw(points)
    if obstacle.is_disc:
        h, (w,) = _vertex_ring(uav, xs, ys, obstacle._fx[0], obstacle._fy[0], obstacle.radius)
        return (h, w), (h, w)
    h, witnesses, features = _polygon_ring(uav, xs, ys, obstacle)
    first = witnesses[0]
    if features is None:
        return (h, first), (h, witnesses[1])
    fx, fy, radius = obstacle._fx, obstacle._fy, obstacle.radius
    core = h + radius
    px, py, nx, ny = first[4], first[5], first[6], first[7]
    on_payload, index = _next_feature(xs, ys, features[0], fx, fy, features[1], px, py,
                                      px - core * nx, py - core * ny, nx, ny)
    if on_payload:
        x, y = xs[index], ys[index]
        sd, _, _, mx, my = _point_polygon(x, y, fx, fy, obstacle._fex, obstacle._fey)
        u = uav[index]
        return (h, first), (sd - radius, _float_witness(u, 1.0, u, 0.0, x, y, mx, my))
    h2, (w2,) = _vertex_ring(uav, xs, ys, fx[index], fy[index], radius)
    return (h, first), (h2, w2)


def _ccw(points: Sequence[Sequence[float]]
         ) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    """The ring counter-clockwise (shoelace sign): (UAV of each vertex, xs, ys)."""
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = points
    area2 = (x1 * y2 - x2 * y1) + (x2 * y3 - x3 * y2) + (x3 * y4 - x4 * y3) + (x4 * y1 - x1 * y4)
    if area2 >= 0:
        return (0, 1, 2, 3), (x1, x2, x3, x4), (y1, y2, y3, y4)
    return (0, 3, 2, 1), (x1, x4, x3, x2), (y1, y4, y3, y2)


def vehicle_contact_floats(x: float, y: float, obstacle: ConvexObstacle,
                           vehicle_radius: float) -> tuple[float, float, float]:
    """Vehicle disc (radius r_v at hardpoint (x, y) [m]) against the obstacle, in floats.

    Returns:
        (h [m], n_x, n_y): h = sd((x, y), core) - r - r_v, n the unit
        normal from the obstacle to the vehicle; dh/dt = n . u_k.
    """
    clear = obstacle.radius + vehicle_radius
    if obstacle.is_disc:
        dx, dy = x - obstacle._fx[0], y - obstacle._fy[0]
        dist = math.sqrt(dx * dx + dy * dy)
        if dist == 0.0:
            return -clear, _UNIT_X[0], _UNIT_X[1]
        return dist - clear, dx / dist, dy / dist
    core, _, _, nx, ny = _point_polygon(x, y, obstacle._fx, obstacle._fy,
                                        obstacle._fex, obstacle._fey)
    return core - clear, nx, ny


def _point_polygon(qx: float, qy: float, xs: Sequence[float], ys: Sequence[float],
                   exs: Sequence[float], eys: Sequence[float]
                   ) -> tuple[float, int, float, float, float]:
    """Signed distance from q to a counter-clockwise convex polygon, in floats.

    Args:
        xs, ys: vertices [m]; exs, eys: edge i from vertex i to i + 1 [m].
    Returns:
        (sd [m], i, t, n_x, n_y): the nearest boundary point is vertex i +
        t edge i, and n is the polygon's outward unit normal there (towards
        q outside; at a vertex, the direction to q).
    """
    best_out = best_in = math.inf
    inside = True
    bi, bt, bgx, bgy = 0, 0.0, 0.0, 0.0
    for i in range(len(xs)):
        ex, ey = exs[i], eys[i]
        wx, wy = qx - xs[i], qy - ys[i]
        side = ex * wy - ey * wx  # > 0: q on the polygon's side of edge i
        if side < 0.0:
            inside = False
            t = (wx * ex + wy * ey) / (ex * ex + ey * ey)
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            gx, gy = wx - t * ex, wy - t * ey  # q minus its nearest point on edge i
            d2 = gx * gx + gy * gy
            if d2 < best_out:
                best_out, bi, bt, bgx, bgy = d2, i, t, gx, gy
        elif inside:
            d2 = side * side / (ex * ex + ey * ey)  # to the edge line
            if d2 < best_in:
                best_in, bi = d2, i
    ex, ey = exs[bi], eys[bi]
    if not inside:
        dist = math.sqrt(best_out)
        if 0.0 < bt < 1.0 or dist == 0.0:
            length = math.sqrt(ex * ex + ey * ey)
            return dist, bi, bt, ey / length, -ex / length
        return dist, bi, bt, bgx / dist, bgy / dist
    wx, wy = qx - xs[bi], qy - ys[bi]
    length2 = ex * ex + ey * ey
    t = (wx * ex + wy * ey) / length2
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    length = math.sqrt(length2)
    return -math.sqrt(best_in) + 0.0, bi, t, ey / length, -ex / length


def _vertex_ring(uav: tuple[int, ...], xs: tuple[float, ...], ys: tuple[float, ...],
                 ox: float, oy: float, radius: float) -> tuple[float, tuple[FloatWitness]]:
    """The point (ox, oy) inflated by ``radius`` [m] (a disc core, or one core
    vertex) against the ring (counter-clockwise xs, ys; UAV ``uav[i]`` at i)."""
    exs = (xs[1] - xs[0], xs[2] - xs[1], xs[3] - xs[2], xs[0] - xs[3])
    eys = (ys[1] - ys[0], ys[2] - ys[1], ys[3] - ys[2], ys[0] - ys[3])
    core, i, t, nx, ny = _point_polygon(ox, oy, xs, ys, exs, eys)
    k = (i + 1) % 4
    # n of the ring points towards the centre; the payload moves away along -n.
    return core - radius, (_float_witness(
        uav[i], 1.0 - t, uav[k], t, (1.0 - t) * xs[i] + t * xs[k],
        (1.0 - t) * ys[i] + t * ys[k], -nx, -ny),)


_Features = tuple[tuple[int, int], tuple[int, int]] | None
"""(payload feature, core feature) of a closest pair, each (i, i) for vertex
i or (i, i') for the edge between adjacent vertices i and i'."""


def _next_feature(ax: Sequence[float], ay: Sequence[float], payload: tuple[int, int],
                  bx: Sequence[float], by: Sequence[float], core: tuple[int, int],
                  px: float, py: float, qx: float, qy: float, nx: float, ny: float
                  ) -> tuple[bool, int]:
    """The sub-feature the second row holds (module docstring, "The second row").

    Args:
        ax, ay: payload vertices in boundary order (either orientation) [m].
        payload: its feature in the closest pair, (k, k) vertex k or (i, i')
            the edge between adjacent vertices i and i'.
        bx, by, core: the same for the core (K >= 3 vertices).
        px, py: the witness point on the payload; qx, qy: on the core [m].
        nx, ny: the witness normal n, unit, from the core to the payload.
    Returns:
        (True, k): payload vertex k; (False, j): core vertex j.

    For each side s = +-1 along the tangent t = (-n_y, n_x), each polygon's
    boundary leaves its witness point along its edge nearest the direction
    s t (for a vertex, the one of its two edges at the least angle to s t;
    for an edge, that edge at angle 0, towards its end on that side). The
    side whose two edges make the smaller total angle (angle_A + angle_B,
    the angle between the two edges as they face each other [rad]) is the
    one that can turn parallel first; its two far ends lie at runs
    l_A, l_B along s t, and the one nearer (the smaller run, the payload's
    on a tie) is the other end of the contact segment the pair would make
    at parallel, hence the feature returned.
    """
    tx, ty = -ny, nx
    best_score, best = math.inf, (True, payload[0])
    for side in (1.0, -1.0):
        dx, dy = side * tx, side * ty
        far_a, run_a, angle_a = _side_edge(ax, ay, payload, px, py, dx, dy, nx, ny)
        far_b, run_b, angle_b = _side_edge(bx, by, core, qx, qy, dx, dy, -nx, -ny)
        score = angle_a + angle_b
        if score < best_score:
            best_score, best = score, ((True, far_a) if run_a <= run_b else (False, far_b))
    return best


def _side_edge(xs: Sequence[float], ys: Sequence[float], feature: tuple[int, int],
               wx: float, wy: float, dx: float, dy: float, nx: float, ny: float
               ) -> tuple[int, float, float]:
    """A polygon's boundary leaving its witness point w in the unit direction d.

    Args:
        feature: (k, k) vertex k or (i, i') an edge.
        nx, ny: the unit normal pointing into the polygon's side (the
            polygon lies where n . (q - w) >= 0, to rounding).
    Returns:
        (the far vertex of the edge taken, its run d . (v - w) [m], the
        edge's angle from d [rad], 0 for an edge feature).
    """
    i0, i1 = feature
    if i0 != i1:  # the edge itself, towards its end on d's side
        r0 = dx * (xs[i0] - wx) + dy * (ys[i0] - wy)
        r1 = dx * (xs[i1] - wx) + dy * (ys[i1] - wy)
        return (i0, r0, 0.0) if r0 >= r1 else (i1, r1, 0.0)
    count = len(xs)
    best_angle, best_vertex = math.inf, i0
    for v in ((i0 - 1) % count, (i0 + 1) % count):
        ex, ey = xs[v] - xs[i0], ys[v] - ys[i0]
        rise = nx * ex + ny * ey
        angle = math.atan2(rise if rise > 0.0 else 0.0, dx * ex + dy * ey)
        if angle < best_angle:
            best_angle, best_vertex = angle, v
    run = dx * (xs[best_vertex] - wx) + dy * (ys[best_vertex] - wy)
    return best_vertex, run, best_angle


def _polygon_ring(uav: tuple[int, ...], xs: tuple[float, ...], ys: tuple[float, ...],
                  obstacle: ConvexObstacle) -> tuple[float, tuple[FloatWitness, ...], _Features]:
    """Polygon core against the ring (counter-clockwise xs, ys; UAV ``uav[i]`` at i).

    Returns:
        (h [m], witnesses, features): features of a single-point contact as
        in :func:`_next_feature` (payload indices of xs, core indices of
        the walk ``obstacle._fx``), None for a contact segment.
    """
    sqrt = math.sqrt
    bex, bey, lb = obstacle._fex, obstacle._fey, obstacle._flen  # B from its lowest vertex
    nb = len(bex)
    # -A from its lowest vertex, which is A's highest (greatest y, then x).
    s = max(range(4), key=lambda k: (ys[k], xs[k]))
    order = (s, (s + 1) % 4, (s + 2) % 4, (s + 3) % 4)
    ax = [xs[k] for k in order]
    ay = [ys[k] for k in order]
    # Edge j of -A runs from -a_j to -a_{j+1}: a_j - a_{j+1}.
    aex = (ax[0] - ax[1], ax[1] - ax[2], ax[2] - ax[3], ax[3] - ax[0])
    aey = (ay[0] - ay[1], ay[1] - ay[2], ay[2] - ay[3], ay[3] - ay[0])
    la = (sqrt(aex[0] * aex[0] + aey[0] * aey[0]), sqrt(aex[1] * aex[1] + aey[1] * aey[1]),
          sqrt(aex[2] * aex[2] + aey[2] * aey[2]), sqrt(aex[3] * aex[3] + aey[3] * aey[3]))
    tol = PARALLEL_TOL
    mx, my = obstacle._fx[0] - ax[0], obstacle._fy[0] - ay[0]  # the lowest vertex of M
    i = j = 0  # B edges and payload edges taken
    # A parallel pair (B edge i, payload edge j) is walked as its two edges
    # of M, in exact angular order, both labelled kind 2; `offset` is the
    # length of the pair walked before the current edge, `partner` says
    # which of the pair comes second (0: no pair pending).
    partner, offset = 0, 0.0
    best_out = best_in = math.inf
    inside = True
    out = inn = (0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    while i < nb or j < 4:
        if partner:
            kind, offset = 2, (la[j] if partner == 1 else lb[i])
            ex, ey = (bex[i], bey[i]) if partner == 1 else (aex[j], aey[j])
        elif i < nb and j < 4:
            ebx, eby, eax, eay = bex[i], bey[i], aex[j], aey[j]
            cross = ebx * eay - eby * eax  # > 0: B's edge comes first
            bound = tol * lb[i] * la[j]
            if -bound <= cross <= bound and ebx * eax + eby * eay > 0.0:
                kind, offset = 2, 0.0
                if cross >= 0.0:
                    ex, ey, partner = ebx, eby, 2
                else:
                    ex, ey, partner = eax, eay, 1
            elif cross > 0.0:
                kind, ex, ey = 0, ebx, eby
            else:
                kind, ex, ey = 1, eax, eay
        elif i < nb:
            kind, ex, ey = 0, bex[i], bey[i]
        else:
            kind, ex, ey = 1, aex[j], aey[j]
        side = ey * mx - ex * my  # cross(e, 0 - m) >= 0: the origin on M's side
        length2 = ex * ex + ey * ey
        if side < 0.0:
            inside = False
            if side * side < best_out * length2:  # the line is nearer than the best so far
                t = -(mx * ex + my * ey) / length2
                t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
                gx, gy = mx + t * ex, my + t * ey
                d2 = gx * gx + gy * gy
                if d2 < best_out:
                    best_out, out = d2, (kind, i, j, t, gx, gy, ex, ey, offset)
        elif inside and side * side < best_in * length2:
            best_in, inn = side * side / length2, (kind, i, j, 0.0, mx, my, ex, ey, offset)
        if kind == 0:
            i += 1
        elif kind == 1:
            j += 1
        elif partner and offset == 0.0:
            pass  # the pair's first edge: its partner comes next
        else:
            i += 1
            j += 1
            partner = 0
        mx, my = mx + ex, my + ey
    if not inside:
        kind, i, j, t, gx, gy, ex, ey, offset = out
        core = sqrt(best_out)
        length = sqrt(ex * ex + ey * ey)
        if 0.0 < t < 1.0 or core == 0.0:
            nx, ny = ey / length, -ex / length  # the edge's outward normal
        else:  # the nearest point of M is a vertex
            nx, ny = -gx / core, -gy / core
    else:
        kind, i, j, _, mx, my, ex, ey, offset = inn
        core = -sqrt(best_in) + 0.0  # + 0.0: no -0.0 when touching
        length2 = ex * ex + ey * ey
        t = -(mx * ex + my * ey) / length2  # the foot on the edge line
        length = sqrt(length2)
        nx, ny = ey / length, -ex / length
        if kind == 2:  # the pair's edges are collinear: the foot may lie on either
            t = min(max(t, -offset / length), (lb[i] + la[j % 4] - offset) / length)
        else:
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    h = core - obstacle.radius
    j %= 4
    i %= nb
    ua, ub = uav[order[j]], uav[order[(j + 1) % 4]]
    xa, ya, xb, yb = ax[j], ay[j], ax[(j + 1) % 4], ay[(j + 1) % 4]
    # The closest pair's features, (i, i) a vertex or (i, i') an edge: the
    # payload's as indices of xs, the core's of the walk (obstacle._fx).
    edge_a, edge_b = (order[j], order[(j + 1) % 4]), (i, (i + 1) % nb)
    if kind == 0:  # payload vertex j against B edge i (or its end t = 0, 1)
        features = ((order[j],) * 2, edge_b if inside or 0.0 < t < 1.0 else
                    ((i,) * 2 if t <= 0.0 else ((i + 1) % nb,) * 2))
        return h, (_float_witness(ua, 1.0, ub, 0.0, xa, ya, nx, ny),), features
    if kind == 1:  # the point at t on payload edge j -> j+1, against B vertex i
        features = (edge_a if inside or 0.0 < t < 1.0 else
                    ((order[j],) * 2 if t <= 0.0 else (order[(j + 1) % 4],) * 2), (i, i))
        return h, (_float_witness(ua, 1.0 - t, ub, t, (1.0 - t) * xa + t * xb,
                                  (1.0 - t) * ya + t * yb, nx, ny),), features
    # A parallel pair: `along` is the nearest point's arc length from the
    # pair's start. B contributes s |e_B| and the payload tau |e_A| to it,
    # s and tau in [0, 1]: the contact segment is that range of tau.
    len_b, len_a = lb[i], la[j]
    along = offset + t * length
    tau_lo = max(0.0, (along - len_b) / len_a)
    tau_hi = min(1.0, along / len_a)
    if tau_hi - tau_lo <= PARALLEL_TOL:  # the edges meet in one point (end to end)
        tau = 0.5 * (tau_lo + tau_hi)
        s_b = (along - tau * len_a) / len_b  # the point's place on B edge i
        tol = PARALLEL_TOL
        features = (edge_a if tol < tau < 1.0 - tol else
                    ((order[j],) * 2 if tau <= tol else (order[(j + 1) % 4],) * 2),
                    edge_b if tol < s_b < 1.0 - tol else
                    ((i,) * 2 if s_b <= tol else ((i + 1) % nb,) * 2))
        return h, (_float_witness(ua, 1.0 - tau, ub, tau, (1.0 - tau) * xa + tau * xb,
                                  (1.0 - tau) * ya + tau * yb, nx, ny),), features
    return h, tuple(_float_witness(ua, 1.0 - tau, ub, tau, (1.0 - tau) * xa + tau * xb,
                                   (1.0 - tau) * ya + tau * yb, nx, ny)
                    for tau in (tau_lo, tau_hi)), None


def _float_witness(ua: int, wa: float, ub: int, wb: float, px: float, py: float,
                   nx: float, ny: float) -> FloatWitness:
    """A FloatWitness with weight wa on UAV ua and wb on UAV ub."""
    w = [0.0, 0.0, 0.0, 0.0]
    w[ua] += wa
    w[ub] += wb
    return (w[0], w[1], w[2], w[3], px, py, nx, ny)
