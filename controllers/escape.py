"""Escape from the QP's local equilibria (Section V), above the QP.

Eq. (19) can bring the formation to rest short of the target: the CLF row's
pull is balanced by obstacle and shape rows (Section V's undesired
equilibria; Grover, Liu and Sycara call it a force equilibrium on the
boundary of the safe set). This layer detects that from the QP's KKT
conditions and steers out of it by moving the CLF target along a global
route (:mod:`controllers.route`). It never removes, loosens or reorders a
safety row: the only thing it changes is the point ``p_T`` of the first CLF
row, so every safety guarantee of the QP holds unchanged
(tests/test_escape.py compares the rows with and without it).

**Detection.** At the QP's optimum x = (u, zeta), the KKT stationarity reads

    P x + sum_r y_r a_r = 0,      y_r >= 0 on active inequality rows,

and the slack column of the CLF target row gives y_clf = 2 w1 zeta_1. A
force equilibrium is u = 0 with zeta_1 > 0: the CLF row is pulling (y_clf
> 0) and the u-part of its pull, y_clf a_clf, is cancelled by the pushes of
active barrier and shape rows. Sampled at the control rate the equilibrium
is rarely a fixed point; measured on the random campaign, the formation
settles into a 2-cycle, u alternating between two nearly opposite inputs
at full speed while the centroid creeps at ~3 mm/s. So the test is on the
input averaged over a window W (the averaged, Filippov, dynamics sits at
the equilibrium): it fires when

  * the progress toward the CLF goal over the last W is below
    ``stall_speed`` W (progress: decrease of the remaining route length),
  * zeta_1 > 0 at every step of the window (the CLF row is held), and
  * at the last step at least one barrier or shape row is active.

The active rows and their multipliers y (from a non-negative least-squares
solve of the stationarity on the active set, independent of the solver) are
reported: they name the obstacles that hold the formation.

**Escape.** At the first detection (or at the start, when asked) the layer
plans a centroid route from the current centroid to the target and feeds
the CLF row a carrot: the point ``lookahead`` ahead along the route of the
centroid's projection on it (pure pursuit). Each further detection blocks
the gaps between the obstacles that held the formation (a wall between each
pair of them, :func:`~controllers.route.gap_obstacle`) and plans again, at
most ``max_replans`` times; after that, or when no route is left, the layer
gives up and reports it. It never loops: every replan adds a wall, and the
replans are capped.

**Backing out.** A wall is kept only when the target stays reachable with
it, and a formation pressed into a gap sits on that gap's wall: its cell is
cut off, the wall is refused and every replan returns the route through the
same gap (measured on a box field: five replans from within 5 cm of each
other, each the same 5.4 m route). Often the formation squeezes through on
the next try, so the first detection replans as above; when the formation
is detected again within 2 s of where it was last detected (it has not got
anywhere), a wall refused because the centroid is within c_hard + 2 s of it
(s: the grid cell) is tried again from the last
point q of the flown centroid path that is out of the gap: q at least
c_hard + 2 s from the wall, and the formation translated there (its
vertices p_k - c + q) out of the gap too, every vertex at least s on q's
side of the line through the two obstacle centres or beside the segment
between them (its far vertex may be deep in the gap when the centroid is
not). When the target is reachable from q with the wall, the wall is kept
and the layer first retraces the flown path toward q (a path the formation
has already flown safely), with the CLF target on it, and follows the route
planned from q as soon as the formation itself is out of the gap (or the
centroid within 2 s of q).

**Unreachable.** Before the first step the route planner is asked whether
the target can be reached at all with the least inradius of any admissible
ring (:func:`~controllers.route.min_inradius`). If not, no controller can
bring the formation there: the layer reports ``unreachable`` at t = 0 and
flies the plain QP, which stays safe.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import nnls

from controllers.cbf_qp import CbfQp
from controllers.cbf_rows import ClfTargetRows
from controllers.convex import ConvexObstacle, disc, point_distances
from controllers.pursuit import (
    NO_ROUTE,
    S_CENTROID_X,
    S_CENTROID_Y,
    S_FLOWN_X,
    S_FLOWN_Y,
    S_GOAL_X,
    S_GOAL_Y,
    S_HELD,
    S_REMAINING,
    S_SEGMENT,
    compiled_pursue,
    compiled_watch,
    forget,
    new_state,
    pursue,
    route_arrays,
    step_context,
    watch,
)
from controllers.qp_result import QpResult
from controllers.route import (
    ClearanceGrid,
    Route,
    gap_obstacle,
    min_inradius,
    plan_route,
    reachable,
)

ACTIVE_ROW_TOL = 1e-6
"""A row counts as active at x when a_r x >= upper_r - ACTIVE_ROW_TOL (scaled by |a_r|)."""

_OBSTACLE_NAME = re.compile(r"(?:^|_)(obstacle|polygon)(\d+)")


@dataclass(frozen=True)
class EscapeParams:
    """Settings of the escape layer (the scenario's ``[escape]`` table).

    Attributes:
        stall_window: W [s] over which progress is measured.
        stall_speed: progress below this [m/s] over W, with the CLF row held
            and a barrier row active, is an equilibrium.
        lookahead: distance of the carrot ahead of the centroid along the route [m].
        resolution: cell side of the route grid [m].
        detour_weight: w of :func:`~controllers.route.plan_route`.
        max_replans: detections after which the layer gives up.
        max_backout: longest stretch of the flown path a route may retrace to
            get off a refused wall (module docstring, "Backing out") [m].
    """

    stall_window: float = 2.0
    stall_speed: float = 0.05
    lookahead: float = 2.0
    resolution: float = 0.1
    detour_weight: float = 4.0
    max_replans: int = 4
    max_backout: float = 4.0


@dataclass
class Detection:
    """One detected equilibrium.

    Attributes:
        time: [s]. centroid: (2,) [m].
        multipliers: KKT multiplier y_r >= 0 of each active barrier, shape
            and CLF row, by row name.
        obstacles: indices (into the planner's obstacle list: discs, then
            polygons) of the obstacles whose rows are active.
        route: the route planned from it, or None (escape off, given up).
        backout: length of the flown path the route retraces first [m]
            (0: none).
    """

    time: float
    centroid: np.ndarray
    multipliers: dict[str, float]
    obstacles: tuple[int, ...]
    route: Route | None = None
    backout: float = 0.0

    def describe(self) -> str:
        rows = ", ".join(f"{name} (y = {y:.3g})" for name, y in self.multipliers.items())
        return (f"t={self.time:.2f} s: equilibrium at centroid "
                f"({self.centroid[0]:.2f}, {self.centroid[1]:.2f}) m; active rows: {rows}")


def kkt_multipliers(qp: CbfQp, p: np.ndarray, result: QpResult) -> dict[str, float]:
    """Multipliers of the active rows of eq. (19) at the solution ``result`` of state p.

    Solves the stationarity P x + A_act^T y = 0 for y >= 0 by non-negative
    least squares (equality rows, whose multiplier is free in sign, enter as
    two columns of opposite sign). Returns {row name: y} for every active
    row that is not an edge or box row."""
    rows = qp.constraint_rows(p)
    x = np.concatenate([result.u.reshape(-1), result.slack])
    ax = rows.A @ x
    scale = np.maximum(np.abs(rows.A).sum(axis=1), 1.0)
    equality = np.isfinite(rows.lower) & (rows.lower == rows.upper)
    upper_active = ax >= rows.upper - ACTIVE_ROW_TOL * scale
    lower_active = np.isfinite(rows.lower) & ~equality & (ax <= rows.lower + ACTIVE_ROW_TOL * scale)
    columns, index = [], []
    for r in np.flatnonzero(equality | upper_active | lower_active):
        if equality[r]:
            columns += [rows.A[r], -rows.A[r]]
            index += [r, r]
        else:
            columns.append((1.0 if upper_active[r] else -1.0) * rows.A[r])
            index.append(r)
    p_diag = np.r_[np.ones(8), 2.0 * qp.params.w1, 2.0 * qp.params.w2]
    if not columns:
        return {}
    y, _ = nnls(np.array(columns).T, -p_diag * x)
    out: dict[str, float] = {}
    for value, r in zip(y, index):
        name = rows.names[r]
        if name.startswith(("edge", "box")) or value <= 0.0:
            continue
        out[name] = out.get(name, 0.0) + float(value)
    return out


def _obstacle_index(name: str, num_discs: int) -> int | None:
    match = _OBSTACLE_NAME.search(name)
    if match is None:
        return None
    kind, number = match.group(1), int(match.group(2)) - 1
    return number if kind == "obstacle" else num_discs + number


@dataclass
class EscapeState:
    """What the layer did, for the log and the metrics.

    Attributes:
        detections: every detected equilibrium, in time order.
        unreachable: the planner proved at the start that no admissible
            ring reaches the target.
        gave_up_time: when the layer stopped escaping (unreachable: 0;
            no route left or ``max_replans`` reached: that detection's time)
            [s], or None.
    """

    detections: list[Detection] = field(default_factory=list)
    unreachable: bool = False
    gave_up_time: float | None = None


class EscapeGuidance:
    """Eq. (19) with the escape layer: the same QP, with a moving CLF target.

    Args:
        qp: the QP; its safety rows are used as they are.
        params: the layer's settings; None turns the layer off (the plain QP,
            with the detections still made and reported).
        period: control period T [s].
    """

    def __init__(self, qp: CbfQp, params: EscapeParams | None, period: float) -> None:
        self.qp, self.params, self.period = qp, params, period
        settings = params or EscapeParams()  # the detector runs either way
        self._settings = settings
        qp_params = qp.params
        self.target = np.array(qp_params.target, dtype=float)
        self._clf = next(f for f in qp.families if isinstance(f, ClfTargetRows))
        self._num_discs = qp_params.num_obstacles
        self.obstacles: list[ConvexObstacle] = [
            disc(c, r) for c, r in zip(qp_params.obstacle_centers, qp_params.obstacle_radii)]
        self.obstacles += list(qp_params.polygon_obstacles)
        self.hard_clearance = min_inradius(qp_params.edge_length, qp_params.delta_min,
                                           qp_params.delta_max)
        """Least centroid clearance of any admissible ring [m] (obstacles inflated)."""
        self.preferred_clearance = qp_params.edge_length / math.sqrt(2.0)
        """The square's circumradius [m]: it passes this in any orientation."""
        self._window = max(1, int(round(settings.stall_window / period)))
        self._walls: list[ConvexObstacle] = []
        self._target_xy = (float(self.target[0]), float(self.target[1]))
        # Stalls are looked for only farther than the standoff from the target
        # (as the rest-based detector of mjsim.metrics does).
        self._pursuit, self._ring = new_state(
            self._target_xy, settings.lookahead, settings.resolution, self._window,
            qp_params.standoff_radius, settings.stall_speed * self._window * period)
        """The step's centroid, flown point, carrot and stall window, and the
        window's ring of remaining route lengths (:mod:`controllers.pursuit`)."""
        self._route = NO_ROUTE
        """The route being followed: (points (K, 2), segment lengths, lengths after) [m]."""
        self._pursue = compiled_pursue or pursue
        self._watch = compiled_watch or watch
        self.step_context = step_context(self._pursuit, self._ring, *self._route)
        """The step's arrays by address, for a compiled caller
        (:func:`~controllers.pursuit.step_context`); rebuilt with the route."""
        self.state = EscapeState()
        self.goal = self._target_xy
        """The CLF target of the last step, (x, y) [m]."""
        self._grid: ClearanceGrid | None = None
        self._started = False
        self._flown: list[tuple[float, float]] = []
        """The centroid's path [m], a point each time it has moved a grid cell."""
        self._backout: tuple[list[tuple[float, float]], float] | None = None
        """(the flown points to retrace, from the centroid back, and their
        length [m]) when the last wall refusal was resolved by backing out."""
        self._onward: np.ndarray | None = None
        """The route on from the back-out point, (K, 2) [m], while the retrace is flown."""
        self._gap: tuple[np.ndarray, np.ndarray] | None = None
        """The obstacle centres (2,) [m] across the gap backed out of."""

    # ------------------------------------------------------------ planning

    def _grid_for(self, centroid: np.ndarray) -> ClearanceGrid:
        """The planning grid (obstacles and walls), rebuilt only when the
        centroid has left it; walls are added to it as they are made."""
        grid = self._grid
        if grid is None or not np.all(
                (centroid >= grid.origin)
                & (centroid <= grid.origin + grid.resolution * (np.array(grid.shape) - 1))):
            points = np.array([centroid, self.target])
            grid = ClearanceGrid(self.obstacles + self._walls, points, self._settings.resolution,
                                 padding=2.0 * self.preferred_clearance + 1.0)
            self._grid = grid
        return grid

    def _close_gaps(self, centroid: np.ndarray, obstacles: list[int],
                    ring: np.ndarray | None) -> None:
        """Wall off the gaps between the obstacles that held the formation, so
        the next route goes around them; the gaps nearest the target first,
        and a wall only when the target stays reachable with it (the gap the
        formation came in by, in a pocket of three, stays open: it is the
        way back out). A wall refused because the centroid sits on it, at a
        detection within 2 s of the previous one, is tried again from a point
        of the flown path out of the gap, for the
        formation ``ring`` (4, 2) [m] as it is (:meth:`_backout_point`).
        Walls only ever add, so the layer cannot loop."""
        self._backout = None
        grid = self._grid_for(centroid)
        walls = []
        for a in range(len(obstacles)):
            for b in range(a + 1, len(obstacles)):
                first, second = self.obstacles[obstacles[a]], self.obstacles[obstacles[b]]
                wall = gap_obstacle(first, second)
                if wall is not None:
                    middle = np.mean(wall.array, axis=0)
                    ends = (np.mean(first.array, axis=0), np.mean(second.array, axis=0))
                    walls.append((float(np.linalg.norm(middle - self.target)), wall, ends))
        near = self.hard_clearance + 2.0 * self._settings.resolution
        offsets = None if ring is None else ring - centroid  # the vertices about the centroid
        detections = self.state.detections  # the current one is the last
        again = len(detections) > 1 and float(np.linalg.norm(
            detections[-2].centroid - centroid)) <= 2.0 * self._settings.resolution
        start = centroid
        for _, wall, ends in sorted(walls, key=lambda item: item[0]):
            walled = grid.adding(wall)
            if reachable(walled, start, self.target, self.hard_clearance):
                grid = walled
                self._walls.append(wall)
            elif (self._backout is None and again
                  and float(point_distances(start, wall)) < near):
                backout = self._backout_point(walled, wall, ends, near, offsets)
                if backout is not None:
                    grid = walled
                    self._walls.append(wall)
                    self._backout = backout
                    self._gap = ends
                    start = np.array(backout[0][-1])
        self._grid = grid

    def _backout_point(self, walled: ClearanceGrid, wall: ConvexObstacle,
                       ends: tuple[np.ndarray, np.ndarray], near: float,
                       offsets: np.ndarray | None
                       ) -> tuple[list[tuple[float, float]], float] | None:
        """The flown path back from the centroid to its last point q at least
        ``near`` [m] from ``wall``, with the ring ``offsets`` (4, 2) [m]
        about q out of the gap between ``ends`` (:meth:`_out_of_gap`; None:
        not checked), from which the target is reachable in ``walled``,
        within ``max_backout`` of path; None when there is none.
        Returns (the points, centroid first; the path's length [m])."""
        flown = self._flown
        points = [flown[-1]]
        length = 0.0
        low = walled.origin
        high = walled.origin + walled.resolution * (np.array(walled.shape) - 1)
        for k in range(len(flown) - 2, -1, -1):
            (ax, ay), (bx, by) = flown[k + 1], flown[k]
            length += math.hypot(bx - ax, by - ay)
            if length > self._settings.max_backout:
                return None
            points.append(flown[k])
            q = np.array(flown[k])
            if not np.all((q >= low) & (q <= high)):
                return None
            if (float(point_distances(q, wall)) >= near
                    and (offsets is None or self._out_of_gap(offsets + q, ends, q))
                    and reachable(walled, q, self.target, self.hard_clearance)):
                return points, length
        return None

    def _out_of_gap(self, points: np.ndarray, ends: tuple[np.ndarray, np.ndarray],
                    side_of: np.ndarray) -> bool:
        """Whether every point (K, 2) [m] is at least s on ``side_of``'s side
        of the line through ``ends`` or beside the segment between them."""
        a, b = ends
        along = b - a
        normal = np.array([-along[1], along[0]]) / np.linalg.norm(along)
        side = 1.0 if float(normal @ (side_of - a)) >= 0.0 else -1.0
        t = (points - a) @ along / float(along @ along)
        inward = side * ((points - a) @ normal)
        return bool(np.all((inward >= self._settings.resolution) | (t < 0.0) | (t > 1.0)))

    def _plan(self, centroid: np.ndarray) -> tuple[Route, np.ndarray | None] | None:
        """The route from the centroid, and the retrace that comes first:
        (the route straight from it, None), or after backing out (the flown
        path to the back-out point and the route on from there, the
        retrace's points (K, 2) [m]); None when there is no route."""
        if self._backout is None:
            route = plan_route(self._grid_for(centroid), centroid, self.target,
                               self.hard_clearance, self.preferred_clearance,
                               self._settings.detour_weight)
            return None if route is None else (route, None)
        retrace, _ = self._backout
        grid = self._grid  # covers the back-out point: it is on the flown path near the centroid
        onward = plan_route(grid, np.array(retrace[-1]), self.target, self.hard_clearance,
                            self.preferred_clearance, self._settings.detour_weight)
        if onward is None:
            return None
        back = np.array([tuple(centroid)] + retrace[1:])
        return Route(np.vstack([back, onward.points[1:]]), onward.clearance), back

    def _follow(self, points: np.ndarray) -> None:
        """Make the polyline ``points`` (K, 2) [m] the route the carrot runs on."""
        self._route = route_arrays(points)
        self._pursuit[S_SEGMENT] = 0
        self.step_context = step_context(self._pursuit, self._ring, *self._route)

    def _start(self, centroid: np.ndarray) -> None:
        self._started = True
        if not self.obstacles:
            return
        grid = self._grid_for(centroid)
        if not reachable(grid, centroid, self.target, self.hard_clearance):
            self.state.unreachable = True
            self.state.gave_up_time = 0.0

    # ------------------------------------------------------------ the step

    def solve(self, p: np.ndarray, time: float) -> QpResult:
        """One control step at positions p (4, 2) [m] and time [s]."""
        self.prepare(p)
        result = self.qp.solve(p)
        self.observe(p, time, result)
        return result

    def observe(self, p: np.ndarray, time: float, result: QpResult) -> None:
        """The step's part after the QP at p (4, 2) [m], time [s], with its
        result: the stall watch, and :meth:`stalled` on a candidate."""
        state = self._pursuit
        if self._watch(state, self._ring, state[S_REMAINING], result.slack[0]):
            self.stalled(p, time, result)

    def prepare(self, p: np.ndarray) -> None:
        """The step's part before the QP, at positions p (4, 2) [m]: the
        centroid, the flown path, the carrot (:func:`~controllers.pursuit.pursue`),
        the start's reachability check and the end of a back-out; sets
        :attr:`goal` and the CLF row's target."""
        state = self._pursuit
        if self._pursue(p, state, *self._route):  # a new point of the flown path
            self.flown_to()
        if not self._started:
            self._start(state[[S_CENTROID_X, S_CENTROID_Y]])
        if self._onward is not None and (
                state[S_REMAINING] <= 2.0 * self._settings.resolution
                or self._out_of_gap(p, self._gap, self._onward[0])):
            self._follow(self._onward)  # backed out: on along the route from here
            self._onward = None
            forget(state)  # the remaining length jumps up: not a stall
            self._pursue(p, state, *self._route)  # c is the flown point: nothing added
        self.set_goal()

    def compiled_ready(self) -> bool:
        """Whether a compiled caller may take this step's pursuit and watch
        itself (:attr:`step_context`): the layer has started and no back-out
        is being flown (whose end :meth:`prepare` checks in Python)."""
        return self._started and self._onward is None

    def flown_to(self) -> None:
        """Add the step's flown point (written by the pursuit) to the flown path."""
        state = self._pursuit
        self._flown.append((float(state[S_FLOWN_X]), float(state[S_FLOWN_Y])))

    def flown_through(self, points: np.ndarray) -> None:
        """Add flown points (K, 2) [m], in order, as :meth:`flown_to` adds one
        (for the steps a compiled caller took in a row, :mod:`mjsim.fused_sample`)."""
        self._flown.extend((float(x), float(y)) for x, y in points)

    def set_goal(self) -> None:
        """:attr:`goal` and the CLF row's target from the step's carrot."""
        self.goal = (float(self._pursuit[S_GOAL_X]), float(self._pursuit[S_GOAL_Y]))
        self._clf.target = self.goal

    def stalled(self, p: np.ndarray, time: float, result: QpResult) -> None:
        """The step at p (4, 2) [m] with QP result ``result`` is a stall
        candidate (:func:`~controllers.pursuit.watch`): find the rows that hold
        the formation; an equilibrium when a barrier or shape row does."""
        state = self._pursuit
        centroid = np.array([state[S_CENTROID_X], state[S_CENTROID_Y]])
        multipliers = kkt_multipliers(self.qp, p, result)
        holding = [n for n in multipliers if n != "clf_target" and n != "clf_circle"]
        if holding:
            self._detected(time, centroid, multipliers, p)
        else:  # slow, but held by nothing: look again a tenth of a window later
            forget(state, max(1, self._window // 10))

    def _detected(self, time: float, centroid: np.ndarray, multipliers: dict[str, float],
                  ring: np.ndarray | None = None) -> None:
        """Record an equilibrium of the ring (4, 2) [m] (None: its centroid
        alone) at ``centroid`` (2,) [m], held by the rows of ``multipliers``,
        and replan."""
        obstacles = sorted({i for name in multipliers
                            if (i := _obstacle_index(name, self._num_discs)) is not None})
        detection = Detection(time, centroid.copy(), multipliers, tuple(obstacles))
        self.state.detections.append(detection)
        forget(self._pursuit)
        self._pursuit[S_HELD] = 0.0
        if self.params is None or self.state.gave_up_time is not None:
            return
        if len(self.state.detections) > self.params.max_replans:
            self.state.gave_up_time = time
            return
        self._close_gaps(centroid, obstacles, ring)
        planned = self._plan(centroid)
        if planned is None:
            self.state.gave_up_time = time
            return
        route, retrace = planned
        detection.route = route
        detection.backout = 0.0 if self._backout is None else self._backout[1]
        if retrace is None:
            self._follow(route.points)
            self._onward = None
        else:  # the retrace first, with the carrot on it; the rest once it is flown
            self._follow(retrace)
            self._onward = route.points[len(retrace) - 1:]


class PlainGuidance:
    """Eq. (19) alone, behind the interface of :class:`EscapeGuidance`: no
    detection and no escape (``--paper-exact`` runs this)."""

    def __init__(self, qp: CbfQp) -> None:
        self.qp = qp
        self.state = EscapeState()
        self.goal = (float(qp.params.target[0]), float(qp.params.target[1]))
        self.hard_clearance = 0.0

    def solve(self, p: np.ndarray, time: float) -> QpResult:
        """One control step at positions p (4, 2) [m]; ``time`` is unused."""
        return self.qp.solve(p)
