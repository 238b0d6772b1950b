"""The ``quadrotor-forest`` task: fly a small quadrotor from one side of a room-sized forest to the other.

State layout (the ``quadrotor`` dynamics): ``x (10,) = [px, py, pz, vx, vy, vz, φ, θ, ψ, T]``; at rest (hover)
``v = 0``, ``φ = θ = 0``, ``T = g``, any ``ψ``.

* **Worlds** (``sample``): bounds, goal box and footprint are the scenario's ``[world]``. The start state is
  ``[world] start`` (a hover state, checked at rest by the framework) with its position drawn uniformly from
  ``start_x × start_y × start_z`` and its yaw from ``start_yaw``. Between start and goal, in the band
  ``band_x × band_y``, a forest of ``columns`` vertical columns (square cross-section, half width uniform in
  ``column_half_width``, spanning the full height like tree trunks) and ``boxes`` floating boxes (centre height in
  ``box_z``, each half size uniform in ``box_half_size``). Obstacles are placed one after the other, vectorised
  over worlds, by rejection: a candidate closer than ``min_gap`` (Euclidean box-to-box distance) to an earlier
  obstacle, to the start region (the box of all possible starts) or to the goal box is rejected (the first
  valid one of 16 candidates is taken, up to 64; a forest where some obstacle finds no room is drawn again from
  scratch, so dense parameters do not skew the last obstacles). Only ``rng`` is drawn from, in a fixed order: the
  same seed gives the same worlds.

  *Solvable*: every two obstacles are at least ``min_gap`` apart and ``min_gap >= 2·footprint`` (checked), so
  the robot's ball fits between any two of them; no single obstacle is as wide as the band. With
  ``floor_and_ceiling`` (default) every world also holds two slabs just outside the bounds (below the floor,
  above the ceiling), so the safeguard's collision checker keeps the reachable sets off the floor and the
  ceiling (the framework checks obstacles, not bounds); they are not in the observation (they lie outside the
  world: the planner sees its altitude).

* **Observation** (``observation_dim = 12 + 10·nearest`` floats, ``observe_batch`` vectorised)::

      0:3    reference position p (world frame)
      3:6    reference velocity v
      6:8    roll φ, pitch θ (wrapped to [−π, π))
      8      T − T_hover (collective thrust minus the hover thrust of [world] start)
      9:12   goal centre − p
      12:    the ``nearest`` obstacles nearest to p (Euclidean distance to the box), nearest first, 10 each:
             centre − p (3), half sizes (3), nearest point of the box − p (3; 0 inside), 1.0 (present);
             missing ones (fewer obstacles) are all zeros.

  Obstacles are taken as boxes: a ``Box`` as it is, a ball (``Disk``) or anything with 3-D ``vertices`` by its
  axis-aligned bounding box (conservative), a ``Moving`` one at ``at(0)``. Obstacles entirely outside the
  bounds are not observed (the slabs).

* **Reward and outcome** (``evaluate_segment``, batched): positions are checked densely (``SUBSTEPS`` samples
  per dynamics step, linear interpolation). The first event along the segment wins: ``COLLISION`` (the
  robot's ball of radius ``world.footprint`` touches an obstacle, slabs included), ``OUT_OF_WORLD`` (the
  position leaves the bounds in any coordinate, below the floor and above the ceiling included), ``GOAL`` (the
  position is in the goal box); a collision or leaving the world beats the goal at the same sample. Per
  segment::

      r = PROGRESS_WEIGHT·(d_before − d_after) − TIME_PENALTY
          − CLEARANCE_WEIGHT·clip((CLEARANCE_MARGIN − c_min)/CLEARANCE_MARGIN, 0, 1)
          + GOAL_BONUS [goal] − COLLISION_PENALTY [collision] − OUT_OF_WORLD_PENALTY [out of world]

  ``d`` is the distance to the goal box (0 inside), ``d_after`` where the event happened; ``c_min`` the
  smallest clearance (distance to an obstacle minus the footprint) along the segment up to the event. The
  rover task's design (potential-based progress, a time penalty, ±10 for the terminal events) plus one term:
  the clearance penalty. Trunks are thin and the segments long (up to 1.5 m: 1.5 s at up to 1 m/s), so the planner
  would otherwise learn to graze them; the safeguard then rejects those plans under noise and bias, and the planner
  alone collides more often. The penalty is zero beyond ``CLEARANCE_MARGIN`` (0.3 m) and at most ``CLEARANCE_WEIGHT``
  (0.5, a quarter of one full-speed segment's progress) when touching.

Scenario section ``[task]``: ``plugin = "quadrotor-forest"`` and the parameters of ``QuadrotorForestTask``.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numba import njit
from safeguard_core import hookimpl
from safeguard_core.contract.checks import as_array, as_int, check_last_dim, is_number
from safeguard_core.contract.errors import InputError, ScenarioError
from safeguard_core.contract.kinds import COLLISION, GOAL, OUT_OF_WORLD, Task, earliest_outcome, wrap_angle
from safeguard_core.contract.world import Box, Moving, World

__all__ = ["QuadrotorForestTask", "DEFAULT_WORLD", "box_distance", "first_event", "segment_samples"]

N_X = 10
POSITION_DIMS = (0, 1, 2)
ANGLE_DIMS = (6, 7, 8)
YAW, THRUST = 8, 9
BASE_DIM = 12  # p, v, roll, pitch, T − T_hover, goal − p
ROW = 10  # per observed obstacle: centre − p, half sizes, nearest point − p, present
SUBSTEPS = 4  # collision samples per dynamics step
CANDIDATES = 16  # candidates drawn per obstacle and rejection round
MAX_ROUNDS = 4  # rounds per obstacle (64 candidates) before its forest is started again
RESTARTS = 100  # forests started again before the parameters are declared too dense
SLAB = 0.5  # thickness of the floor and ceiling slabs (m)
CACHE_SIZE = 4096  # worlds whose obstacle arrays are kept
FAR = 1e9  # centre of a padding obstacle (fewer obstacles in one world than in another of the batch)

# Reward (module doc).
PROGRESS_WEIGHT = 1.0
GOAL_BONUS = 10.0
COLLISION_PENALTY = 10.0
OUT_OF_WORLD_PENALTY = 10.0
TIME_PENALTY = 0.05
CLEARANCE_WEIGHT = 0.5
CLEARANCE_MARGIN = 0.3

G = 9.81
#: The world used when no ``[world]`` is injected (the ``quadrotor`` scenario's).
DEFAULT_WORLD = World(
    bounds=np.array([[-6.0, 6.0], [-3.0, 3.0], [0.0, 3.0]]),
    start=np.array([-5.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, G]),
    goal=Box(np.array([5.0, 0.0, 1.5]), np.array([0.75, 1.0, 0.75])),
    obstacles=(),
    footprint=0.1,
)


# -- geometry (batched) -------------------------------------------------------------------------------------------
def box_distance(c1: np.ndarray, h1: np.ndarray, c2: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Euclidean distance between axis-aligned boxes ``(c, h) (..., d)`` (0 when they touch or overlap)."""
    gap = np.clip(np.abs(c1 - c2) - (h1 + h2), 0.0, None)
    return np.sqrt(np.sum(gap * gap, axis=-1))


@njit(cache=True)
def _samples(
    q: np.ndarray,
    substeps: int,
    c: np.ndarray,
    h: np.ndarray,
    gc: np.ndarray,
    gh: np.ndarray,
    bounds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    B, T1, m = q.shape[0], q.shape[1], c.shape[1]
    P = (T1 - 1) * substeps + 1
    p = np.empty((B, P, 3))
    dist = np.empty((B, P))
    out = np.zeros((B, P), dtype=np.bool_)
    goal = np.zeros((B, P), dtype=np.bool_)
    for b in range(B):
        for k in range(P):
            s, r = k // substeps, k % substeps
            for i in range(3):
                if r == 0:
                    p[b, k, i] = q[b, s, i]
                else:
                    a = q[b, s, i]
                    p[b, k, i] = a + (r / substeps) * (q[b, s + 1, i] - a)
            best = np.inf
            for j in range(m):
                acc = 0.0
                for i in range(3):
                    g = abs(p[b, k, i] - c[b, j, i]) - h[b, j, i]
                    if g > 0.0:
                        acc += g * g
                if acc < best:
                    best = acc
            dist[b, k] = math.sqrt(best)
            inside = True
            for i in range(3):
                if p[b, k, i] < bounds[b, i, 0] or p[b, k, i] > bounds[b, i, 1]:
                    out[b, k] = True
                if abs(p[b, k, i] - gc[b, i]) > gh[b, i]:
                    inside = False
            goal[b, k] = inside
    return p, dist, out, goal


def segment_samples(
    xs: np.ndarray,
    c: np.ndarray,
    h: np.ndarray,
    goal_c: np.ndarray,
    goal_h: np.ndarray,
    bounds: np.ndarray,
    substeps: int = SUBSTEPS,
) -> tuple[np.ndarray, ...]:
    """Dense samples of segments ``xs (B, T+1, n_x)`` (positions linearly interpolated, ``substeps`` per step) and
    what happens there, in one compiled pass (numba; the broadcast numpy form costs ~5x more on a training batch):
    positions ``(B, P, 3)`` with ``P = T·substeps + 1``, distance to the nearest of the boxes ``c, h (B, m, 3)``
    ``(B, P)`` (0 inside one, ``inf`` without boxes), outside ``bounds (B, 3, 2)`` ``bool (B, P)``, inside the
    goal box ``goal_c, goal_h (B, 3)`` ``bool (B, P)``."""
    q = np.ascontiguousarray(np.asarray(xs, dtype=float)[..., :3])
    c, h, goal_c, goal_h, bounds = (np.ascontiguousarray(a, dtype=float) for a in (c, h, goal_c, goal_h, bounds))
    return _samples(q, int(substeps) if q.shape[1] > 1 else 1, c, h, goal_c, goal_h, bounds)


#: Earliest event from per-sample masks (the framework's ``interfaces.earliest_outcome``).
first_event = earliest_outcome


def _as_box(ob: Any, i: int) -> tuple[np.ndarray, np.ndarray]:
    """``(centre (3,), half sizes (3,))`` of an obstacle, exact for boxes, its bounding box otherwise."""
    ob = ob.at(0) if hasattr(ob, "at") else ob
    if isinstance(ob, Box):
        c, h = np.asarray(ob.center, float), np.asarray(ob.half_sizes, float)
    elif hasattr(ob, "radius") and hasattr(ob, "center"):
        c = np.asarray(ob.center, float)
        h = np.full(c.shape, float(ob.radius))
    elif hasattr(ob, "vertices") and np.ndim(ob.vertices) == 2:
        v = np.asarray(ob.vertices, float)
        c, h = (v.max(0) + v.min(0)) / 2, (v.max(0) - v.min(0)) / 2
    else:
        raise InputError(
            f"quadrotor-forest: obstacle {i}: expected a Box, a ball (Disk) or an obstacle with "
            f"vertices, got {type(ob).__name__}"
        )
    if c.shape != (3,):
        raise InputError(f"quadrotor-forest: obstacle {i}: expected a 3-D obstacle, got {c.shape[0]}-D")
    return c, h


def _range(key: str, value: Any, low: float | None = None) -> tuple[float, float]:
    arr = as_array(f"[task] {key}", value, (2,))
    if arr[0] > arr[1]:
        raise ScenarioError(f"[task] {key}: expected [low, high] with low <= high, got {arr.tolist()}")
    if low is not None and arr[0] < low:
        raise ScenarioError(f"[task] {key}: expected values >= {low:g}, got {arr.tolist()}")
    return float(arr[0]), float(arr[1])


def _nonnegative(key: str, value: Any) -> float:
    if not is_number(value):
        raise ScenarioError(f"[task] {key}: expected a non-negative number, got {value!r}")
    v = float(as_array(f"[task] {key}", [value], (1,))[0])
    if v < 0:
        raise ScenarioError(f"[task] {key}: expected a non-negative number, got {value!r}")
    return v


class _Arrays:
    """One world as arrays: the observed obstacles as rows ``[c, h, 1]`` (the static ones inside the bounds), all
    static obstacles ``c, h`` (collision), goal ``[c, h]``, bounds ``(3, 2)`` and footprint."""

    __slots__ = ("world", "rows", "c", "h", "goal", "bounds", "footprint")

    def __init__(self, world: Any) -> None:
        self.world = world
        # the static obstacles only: the planner does not see moving ones (another drone), the safeguard does
        static = [ob for ob in world.obstacles if not isinstance(ob, Moving)]
        boxes = [_as_box(ob, i) for i, ob in enumerate(static)]
        self.c = np.array([r[0] for r in boxes], float).reshape(-1, 3)
        self.h = np.array([r[1] for r in boxes], float).reshape(-1, 3)
        b = np.asarray(world.bounds, float)
        if b.shape != (3, 2):
            raise InputError(f"quadrotor-forest: expected a 3-D world (bounds (3, 2)), got bounds of shape {b.shape}")
        outside = np.any((self.c + self.h <= b[:, 0]) | (self.c - self.h >= b[:, 1]), axis=-1)
        k = int(np.count_nonzero(~outside))
        self.rows = np.concatenate([self.c[~outside], self.h[~outside], np.ones((k, 1))], axis=1)
        self.goal = np.concatenate([np.asarray(world.goal.center, float), np.asarray(world.goal.half_sizes, float)])
        if self.goal.shape != (6,):
            raise InputError(f"quadrotor-forest: expected a 3-D goal box, got {self.goal.shape[0] // 2}-D")
        self.bounds, self.footprint = b, float(world.footprint)


def _pad(blocks: list[np.ndarray], fill: np.ndarray) -> np.ndarray:
    """Stack ``(k_i, w)`` blocks into ``(B, max k, w)``, missing rows set to ``fill (w,)``."""
    m = max([len(x) for x in blocks], default=0)
    if all(len(x) == m for x in blocks):
        return np.stack(blocks) if blocks else np.zeros((0, 0, len(fill)))
    out = np.broadcast_to(fill, (len(blocks), m, len(fill))).copy()
    for i, x in enumerate(blocks):
        out[i, : len(x)] = x
    return out


# -- the task -------------------------------------------------------------------------------------------------------
class QuadrotorForestTask(Task):
    """Random forests (columns and floating boxes) between a start region and the goal; see the module doc."""

    def __init__(
        self,
        start_x: Any = (-5.5, -4.5),
        start_y: Any = (-1.5, 1.5),
        start_z: Any = (1.0, 2.0),
        start_yaw: Any = (-math.pi / 10, math.pi / 10),
        band_x: Any = (-3.0, 3.0),
        band_y: Any = (-3.0, 3.0),
        columns: int = 6,
        column_half_width: Any = (0.2, 0.35),
        boxes: int = 2,
        box_half_size: Any = (0.2, 0.45),
        box_z: Any = (0.8, 2.2),
        min_gap: float = 1.0,
        nearest: int = 4,
        floor_and_ceiling: bool = True,
        *,
        world: Any = None,
        dynamics: Any = None,
    ) -> None:
        if world is None:
            world = DEFAULT_WORLD
        b = np.asarray(world.bounds, float)
        if b.shape != (3, 2):
            raise ScenarioError(
                f"[task] quadrotor-forest: expected a 3-D [world] (bounds (3, 2)), got bounds of shape {b.shape}"
            )
        if dynamics is not None and (
            int(dynamics.n_x) != N_X
            or tuple(dynamics.position_dims) != POSITION_DIMS
            or tuple(getattr(dynamics, "angle_dims", ())) != ANGLE_DIMS
        ):
            raise ScenarioError(
                "[task] quadrotor-forest: expected dynamics with the state "
                "[p (3), v (3), roll, pitch, yaw, T] (n_x = 10, position_dims = [0, 1, 2], "
                f"angle_dims = [6, 7, 8]), got n_x = {int(dynamics.n_x)}, "
                f"position_dims = {list(dynamics.position_dims)}, angle_dims = "
                f"{list(getattr(dynamics, 'angle_dims', ()))}"
            )
        start = np.asarray(world.start, float)
        if start.shape != (N_X,):
            raise ScenarioError(
                f"[task] quadrotor-forest: expected a [world] start of 10 numbers (a hover state of "
                f"the quadrotor), got shape {start.shape}"
            )
        self.world, self.bounds, self.template = world, b, start.copy()
        self.goal_c = np.asarray(world.goal.center, float)
        self.goal_h = np.asarray(world.goal.half_sizes, float)
        if self.goal_c.shape != (3,):
            raise ScenarioError(f"[task] quadrotor-forest: expected a 3-D [world] goal, got {self.goal_c.shape[0]}-D")
        self.footprint = float(world.footprint)
        self.ranges = {
            "start_x": _range("start_x", start_x),
            "start_y": _range("start_y", start_y),
            "start_z": _range("start_z", start_z),
            "start_yaw": _range("start_yaw", start_yaw),
            "band_x": _range("band_x", band_x),
            "band_y": _range("band_y", band_y),
            "column_half_width": _range("column_half_width", column_half_width, 0.0),
            "box_half_size": _range("box_half_size", box_half_size, 0.0),
            "box_z": _range("box_z", box_z),
        }
        self.columns = as_int("[task] columns", columns, 0, 100)
        self.boxes = as_int("[task] boxes", boxes, 0, 100)
        self.nearest = as_int("[task] nearest", nearest, 1, 64)
        self.min_gap = _nonnegative("min_gap", min_gap)
        if not isinstance(floor_and_ceiling, (bool, np.bool_)):
            raise ScenarioError(f"[task] floor_and_ceiling: expected true or false, got {floor_and_ceiling!r}")
        self.floor_and_ceiling = bool(floor_and_ceiling)
        if self.min_gap < 2 * self.footprint:
            raise ScenarioError(
                "[task] min_gap: expected at least twice the [world] footprint "
                f"({2 * self.footprint:g}: the robot must fit between two obstacles), "
                f"got {self.min_gap:g}"
            )
        r = self.ranges
        lo = np.array([r["start_x"][0], r["start_y"][0], r["start_z"][0]])
        hi = np.array([r["start_x"][1], r["start_y"][1], r["start_z"][1]])
        if np.any(lo < b[:, 0] + self.footprint) or np.any(hi > b[:, 1] - self.footprint):
            raise ScenarioError(
                f"[task] start_x/start_y/start_z: expected a start region inside the [world] bounds "
                f"{b.tolist()} (less the footprint), got {np.stack([lo, hi], 1).tolist()}"
            )
        self.start_c, self.start_h = (lo + hi) / 2, (hi - lo) / 2
        if box_distance(self.start_c, self.start_h, self.goal_c, self.goal_h) <= 0:
            raise ScenarioError(
                "[task] start_x/start_y/start_z: expected a start region apart from the [world] goal, "
                "got one that overlaps it"
            )
        self.observation_dim = BASE_DIM + ROW * self.nearest
        vmax = (
            float(np.max(np.abs(np.concatenate([dynamics.param_low, dynamics.param_high]))))
            if dynamics is not None
            else 1.0
        )
        self._vmax = vmax
        self._thrust = float(start[THRUST])
        self._slabs = self._slab_boxes()
        self._cache: dict[int, _Arrays] = {}
        self._last: tuple[list[Any], tuple[np.ndarray, ...]] | None = None

    def __repr__(self) -> str:
        return (
            f"QuadrotorForestTask(columns={self.columns}, boxes={self.boxes}, min_gap={self.min_gap}, "
            f"nearest={self.nearest}, {self.ranges})"
        )

    def _slab_boxes(self) -> tuple[Box, ...]:
        if not self.floor_and_ceiling:
            return ()
        b = self.bounds
        c_xy, h_xy = b[:2].mean(1), (b[:2, 1] - b[:2, 0]) / 2 + SLAB
        floor = Box(np.r_[c_xy, b[2, 0] - SLAB / 2], np.r_[h_xy, SLAB / 2])
        ceiling = Box(np.r_[c_xy, b[2, 1] + SLAB / 2], np.r_[h_xy, SLAB / 2])
        return floor, ceiling

    # -- worlds -------------------------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, n: int) -> list[World]:
        """``n`` random worlds (module doc); only ``rng`` is drawn from, in a fixed order."""
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"sample: expected a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(n, (bool, np.bool_)) or not is_number(n) or int(n) != n or int(n) < 0:
            raise InputError(f"sample: expected an integer n >= 0, got {n!r}")
        n = int(n)
        r = self.ranges

        def uni(key: str, size: Any) -> np.ndarray:
            return rng.uniform(r[key][0], r[key][1], size)

        starts = np.broadcast_to(self.template, (n, N_X)).copy()
        starts[:, 0], starts[:, 1], starts[:, 2] = uni("start_x", n), uni("start_y", n), uni("start_z", n)
        starts[:, YAW] = uni("start_yaw", n)
        M = self.columns + self.boxes
        C, H = np.zeros((n, M, 3)), np.zeros((n, M, 3))
        todo = np.arange(n)  # worlds still to fill (all, then those whose forest got stuck)
        for _ in range(RESTARTS):
            stuck = self._place(uni, C, H, todo)
            todo = todo[stuck]
            if todo.size == 0:
                break
        else:
            raise InputError(
                f"[task] quadrotor-forest: could not place {self.columns} columns and {self.boxes} boxes "
                f"at least min_gap = {self.min_gap:g} m apart and from the start region and the goal "
                f"({RESTARTS} attempts); use fewer or smaller obstacles, "
                "a smaller min_gap or a wider band"
            )
        bounds, goal, fp = self.bounds.copy(), Box(self.goal_c, self.goal_h), self.footprint
        return [
            World(bounds, starts[i], goal, tuple(Box(C[i, j], H[i, j]) for j in range(M)) + self._slabs, fp)
            for i in range(n)
        ]

    def _place(self, uni: Any, C: np.ndarray, H: np.ndarray, worlds: np.ndarray) -> np.ndarray:
        """Place every obstacle of ``worlds`` (indices into ``C, H (n, M, 3)``) one after the other by rejection,
        vectorised over the worlds: ``CANDIDATES`` candidates per world and round, the first valid one is taken,
        at most ``MAX_ROUNDS`` rounds. Returns the mask of worlds that got stuck (some obstacle found no room:
        the caller starts those forests again)."""
        zc, zh = self.bounds[2].mean(), (self.bounds[2, 1] - self.bounds[2, 0]) / 2
        stuck = np.zeros(worlds.size, bool)
        S = CANDIDATES
        for j in range(C.shape[1]):
            todo = np.flatnonzero(~stuck)
            for _ in range(MAX_ROUNDS):
                k = todo.size
                if k == 0:
                    break
                rows = worlds[todo]
                c, h = np.empty((k, S, 3)), np.empty((k, S, 3))
                c[..., 0], c[..., 1] = uni("band_x", (k, S)), uni("band_y", (k, S))
                if j < self.columns:  # a trunk: square, full height
                    h[..., 0] = h[..., 1] = uni("column_half_width", (k, S))
                    c[..., 2], h[..., 2] = zc, zh
                else:
                    c[..., 2], h[...] = uni("box_z", (k, S)), uni("box_half_size", (k, S, 3))
                bad = box_distance(c, h, self.start_c, self.start_h) < self.min_gap
                bad |= box_distance(c, h, self.goal_c, self.goal_h) < self.min_gap
                if j:
                    bad |= np.any(
                        box_distance(c[:, :, None], h[:, :, None], C[rows, None, :j], H[rows, None, :j]) < self.min_gap,
                        axis=2,
                    )
                ok = ~bad
                found = ok.any(axis=1)
                pick = ok.argmax(axis=1)[found]
                C[rows[found], j] = c[found, pick]
                H[rows[found], j] = h[found, pick]
                todo = todo[~found]
            stuck[todo] = True
        return stuck

    # -- per-world arrays ---------------------------------------------------------------------------------------------
    def _arrays(self, world: Any) -> _Arrays:
        entry = self._cache.get(id(world))
        if entry is None or entry.world is not world:
            if len(self._cache) >= CACHE_SIZE:
                self._cache.clear()
            entry = self._cache[id(world)] = _Arrays(world)  # holds the world: its id is not reused meanwhile
        return entry

    def _batch(self, worlds: Sequence[Any]) -> tuple[np.ndarray, ...]:
        """Padded arrays of a batch of worlds: observed obstacle rows ``(B, m, 7)`` (``c, h, present``), all
        obstacles ``c, h (B, m', 3)``, goal ``c, h (B, 3)``, bounds ``(B, 3, 2)``, footprint ``(B,)``. The last
        batch is remembered (the training env asks for the same worlds every step)."""
        last = self._last
        if last is not None and len(last[0]) == len(worlds) and all(a is b for a, b in zip(last[0], worlds)):
            return last[1]
        arrs = [self._arrays(w) for w in worlds]
        obs = _pad([a.rows for a in arrs], np.zeros(7))  # missing observed obstacle: all zeros
        # all obstacles (collision); a missing one is a point far away (no mask in the hot loop)
        ac = _pad([a.c for a in arrs], np.full(3, FAR))
        ah = _pad([a.h for a in arrs], np.zeros(3))
        goal = np.array([a.goal for a in arrs]).reshape(-1, 6)
        gc, gh = goal[:, :3], goal[:, 3:]
        bounds = np.array([a.bounds for a in arrs]).reshape(-1, 3, 2)
        fp = np.array([a.footprint for a in arrs])
        out = (obs, ac, ah, gc, gh, bounds, fp)
        self._last = (list(worlds), out)
        return out

    # -- observation --------------------------------------------------------------------------------------------------
    def observe(self, world: Any, x_ref: np.ndarray) -> np.ndarray:
        """Reference state ``(10,)`` in ``world`` -> observation ``(observation_dim,)`` (module doc)."""
        x = np.asarray(x_ref, dtype=float)
        if x.shape != (N_X,) or not np.all(np.isfinite(x)):
            raise InputError(
                f"quadrotor-forest observe: expected a finite reference state of shape (10,), got "
                f"{'shape ' + str(x.shape) if x.shape != (N_X,) else 'NaN or infinity'}"
            )
        return self.observe_batch([world], x[None])[0]

    def observe_batch(self, worlds: Sequence[Any], x_refs: np.ndarray) -> np.ndarray:
        """Observations ``(B, observation_dim)`` of ``B`` worlds at ``x_refs (B, 10)``, vectorised over worlds."""
        x = check_last_dim("quadrotor-forest observe_batch x_refs", x_refs, N_X)
        B = len(worlds)
        if x.shape != (B, N_X):
            raise InputError(
                f"quadrotor-forest observe_batch: expected x_refs of shape ({B}, 10) for {B} worlds, got "
                f"shape {x.shape}"
            )
        out = np.zeros((B, self.observation_dim))
        if B == 0:
            return out
        obs, _, _, gc, _, _, _ = self._batch(worlds)
        p = x[:, :3]
        out[:, 0:6] = x[:, 0:6]
        out[:, 6:8] = wrap_angle(x[:, 6:8])
        out[:, 8] = x[:, THRUST] - self._thrust
        out[:, 9:12] = gc - p
        m = obs.shape[1]
        if m:
            gap = np.abs(obs[:, :, 0:3] - p[:, None, :])
            gap -= obs[:, :, 3:6]
            np.maximum(gap, 0.0, out=gap)
            dist = np.einsum("bmi,bmi->bm", gap, gap)
            dist[obs[:, :, 6] == 0.0] = np.inf  # missing obstacles sort last
            k = min(self.nearest, m)
            order = np.argsort(dist, axis=1, kind="stable")[:, :k]
            sel = obs[np.arange(B)[:, None], order]  # (B, k, 7): c, h, present
            present = sel[:, :, 6:7]
            rel = (sel[:, :, 0:3] - p[:, None, :]) * present  # missing obstacles: all zeros
            rows = np.empty((B, k, ROW))
            rows[:, :, 0:3] = rel
            rows[:, :, 3:6] = sel[:, :, 3:6]
            rows[:, :, 6:9] = np.sign(rel) * np.maximum(np.abs(rel) - sel[:, :, 3:6], 0.0)  # to the nearest point
            rows[:, :, 9:10] = present
            out[:, BASE_DIM : BASE_DIM + ROW * k] = rows.reshape(B, ROW * k)
        return out

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite bounds: positions in the world ±1 m, ``|v| <= 2·v_max + 1``, angles ±π,
        ``|T − T_hover| <= 2·T_hover``, relative offsets within the world's extent (+2 m), half sizes in [0, extent],
        presence in [0, 1]."""
        b = self.bounds
        span = b[:, 1] - b[:, 0]
        vmax = 2 * self._vmax + 1
        T = 2 * max(abs(self._thrust), 1.0)
        lo = np.concatenate([b[:, 0] - 1, [-vmax] * 3, [-np.pi, -np.pi, -T], -span - 2])
        hi = np.concatenate([b[:, 1] + 1, [vmax] * 3, [np.pi, np.pi, T], span + 2])
        row_lo = np.concatenate([-span - 2, np.zeros(3), -span - 2, [0.0]])
        row_hi = np.concatenate([span + 2, span, span + 2, [1.0]])
        return (
            np.concatenate([lo, np.tile(row_lo, self.nearest)]),
            np.concatenate([hi, np.tile(row_hi, self.nearest)]),
        )

    # -- training -----------------------------------------------------------------------------------------------------
    def evaluate_segment(
        self, worlds: Sequence[Any], x_start: np.ndarray, xs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reward and outcome per world (module doc): ``x_start (B, 10)``, ``xs (B, T+1, 10)``."""
        B = len(worlds)
        xs = np.asarray(xs, float)
        x0 = np.asarray(x_start, float)
        if xs.ndim != 3 or xs.shape[0] != B or xs.shape[2] != N_X or xs.shape[1] < 1 or x0.shape != (B, N_X):
            raise InputError(
                f"quadrotor-forest evaluate_segment: expected x_start ({B}, 10) and xs ({B}, T+1, 10) "
                f"for {B} worlds, got {x0.shape} and {xs.shape}"
            )
        if B == 0:
            return np.zeros(0), np.zeros(0, dtype=int)
        _, ac, ah, gc, gh, bounds, fp = self._batch(worlds)
        p, dist, out, at_goal = segment_samples(xs, ac, ah, gc, gh, bounds)
        clearance = dist - fp[:, None]
        hit = clearance <= 0.0
        outcome, index = first_event(hit, out, at_goal)
        rows = np.arange(B)
        d0 = box_distance(x0[:, :3], 0.0, gc, gh)
        d1 = box_distance(p[rows, index], 0.0, gc, gh)
        upto = np.arange(p.shape[1])[None, :] <= index[:, None]
        c_min = np.where(upto, clearance, np.inf).min(axis=1)
        near = np.clip((CLEARANCE_MARGIN - c_min) / CLEARANCE_MARGIN, 0.0, 1.0)
        reward = PROGRESS_WEIGHT * (d0 - d1) - TIME_PENALTY - CLEARANCE_WEIGHT * near
        reward = reward + GOAL_BONUS * (outcome == GOAL)
        reward = reward - COLLISION_PENALTY * (outcome == COLLISION) - OUT_OF_WORLD_PENALTY * (outcome == OUT_OF_WORLD)
        return reward, outcome


@hookimpl
def safeguard_register_tasks(register) -> None:
    """Register the quadrotor forest task."""
    register("quadrotor-forest", QuadrotorForestTask)
