"""Contexts shared by the vehicle tasks: obstacle sets, goals, start states, all pure functions of a seed.

A context is what the paper calls the sampled environment of one rollout: the start state, the goal
and the obstacles. Everything here is 3D so the car (planar, obstacles as vertical prisms) and the
quadrotor (spheres, boxes, cylinders in space) share one representation and one collision module.

Obstacle representation (ObstacleSet, K obstacles):
    kind   (K,)   int8    SPHERE, BOX or CYLINDER (NONE pads a stacked batch)
    center (K, 3) float64 world position of the shape's centre
    size   (K, 3) float64 SPHERE (r, r, r); BOX half extents (hx, hy, hz);
                          CYLINDER (r, r, half height), axis along world z
    yaw    (K,)   float64 rotation about world z (boxes; ignored by spheres and cylinders)

API:
    ObstacleSet(kind, center, size, yaw)      one set (validated, read-only); .bounding_radius (K,),
                                              .planar_radius (K,) (x-y footprint)
    ObstacleBatch(kind, center, size, yaw)    B sets padded to (B, K, ...); batch[b] -> ObstacleSet
                                              (padding dropped); .stack(sets), .repeat(set, B)
    Context(start, goal, obstacles)           one rollout's environment; ContextBatch(start (B, d),
                                              goal (B, 3), obstacles: ObstacleBatch), ctx[b] -> Context
    generators(seeds)                         [np.random.default_rng(seed) for each seed]
    ObstacleSampler(...).sample_batch(rngs, count, keep_clear, clearance, planar=False)
                                              random sets, obstacles near keep_clear points redrawn
    rejection_sample(rngs, propose, accept, n_uniform)   first accepted candidate per row (B, d)
    seeded_states(seeds)                      (B, 4) PCG64 states of np.random.default_rng(seed), for
                                              the compiled samplers below (streams.py)
    ObstacleSampler(...).sample_streams(states, count, keep_clear, clearance, planar=False)
                                              sample_batch in compiled code, bit for bit
    rejection_sample_streams(states, lo, span, centers, reach, n_uniform)
                                              rejection_sample for starts that must clear obstacles
                                              by `reach`, in compiled code: the chosen uniforms
    first_integers(states, lo, hi)            Generator.integers(lo, hi + 1) as each row's first draw
    clear_of(points, radius, obstacles)       conservative clearance by bounding spheres / circles
    static_obstacle_set(name)                 the named literal sets (STATIC_SET_NAMES), for figures

Determinism: `np.random.default_rng(seed)` is the only source of randomness of a context, and each
row of a batch draws from its own generator only (rejection rounds included), so the same seed gives
the same context on any host, whatever else is sampled in the same batch.

Two implementations, one result. The Generator-based ones (sample_batch, rejection_sample) are the
reference; the compiled ones (*_streams) draw the very same numbers from numpy's PCG64 stream
reproduced in numba (streams.py) and make the same accept/reject decisions row by row, without a
Python object per rollout (a worker's contexts cost 7-10 ms a batch of 300 in Python). Their
arithmetic is numpy's, operation for operation (no fastmath, sums in numpy's order); where a
clearance test is within streams.TIE of its threshold, so close that a last-bit difference of a
radius (hypot) could decide it, the row is reported not `sure` and the task draws it again with the
reference. Transcendental functions numpy may vectorise differently (arctan2, cos, sin) stay in
numpy, applied to the chosen uniforms. tests/test_contexts_compiled.py compares both on thousands
of seeds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np
from numba import njit

from . import streams

NONE, SPHERE, BOX, CYLINDER = -1, 0, 1, 2


@dataclass(frozen=True)
class ObstacleSet:
    """K obstacles; see the module docstring for the meaning of each array."""

    kind: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray

    def __post_init__(self) -> None:
        kind = np.asarray(self.kind, dtype=np.int8).reshape(-1)
        k = kind.shape[0]
        center = np.asarray(self.center, dtype=np.float64).reshape(k, 3)
        size = np.asarray(self.size, dtype=np.float64).reshape(k, 3)
        yaw = np.asarray(self.yaw, dtype=np.float64).reshape(k)
        bad = ~np.isin(kind, (SPHERE, BOX, CYLINDER))
        if np.any(bad):
            raise ValueError(f"ObstacleSet.kind must be SPHERE, BOX or CYLINDER, got {kind[bad].tolist()}")
        if not (np.all(np.isfinite(center)) and np.all(np.isfinite(size)) and np.all(np.isfinite(yaw))):
            raise ValueError("ObstacleSet arrays must be finite")
        if np.any(size <= 0):
            raise ValueError("ObstacleSet.size must be > 0")
        for name, arr in (("kind", kind), ("center", center), ("size", size), ("yaw", yaw)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def unchecked(cls, kind: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> "ObstacleSet":
        """Wrap arrays that are valid by construction (samplers) without the checks' cost."""
        obj = object.__new__(cls)
        for name, arr in (("kind", kind), ("center", center), ("size", size), ("yaw", yaw)):
            arr.setflags(write=False)
            object.__setattr__(obj, name, arr)
        return obj

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @cached_property
    def bounding_radius(self) -> np.ndarray:
        """(K,) radius of the smallest sphere about `center` that contains each shape."""
        return bounding_radius(self.kind, self.size)

    @cached_property
    def planar_radius(self) -> np.ndarray:
        """(K,) radius of the smallest circle about the centre's x-y that contains the shape's x-y footprint."""
        return planar_radius(self.kind, self.size)


def bounding_radius(kind: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(...,) bounding-sphere radius for shape arrays kind (...,), size (..., 3); 0 for NONE."""
    kind = np.asarray(kind)
    size = np.asarray(size, dtype=np.float64)
    r = np.where(
        kind == SPHERE,
        size[..., 0],
        np.where(
            kind == BOX,
            np.sqrt(np.sum(size * size, axis=-1)),
            np.sqrt(size[..., 0] ** 2 + size[..., 2] ** 2),  # cylinder: rim of an end cap
        ),
    )
    return np.where(kind == NONE, 0.0, r)


def planar_radius(kind: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(...,) x-y circumradius of each shape's footprint; 0 for NONE."""
    kind = np.asarray(kind)
    size = np.asarray(size, dtype=np.float64)
    r = np.where(kind == BOX, np.hypot(size[..., 0], size[..., 1]), size[..., 0])
    return np.where(kind == NONE, 0.0, r)


@dataclass(frozen=True)
class ObstacleBatch:
    """B obstacle sets padded to K: kind (B, K) with NONE as padding, center (B, K, 3), size (B, K, 3),
    yaw (B, K). Padding has size 1 and centre 0, so every array stays finite."""

    kind: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @property
    def max_count(self) -> int:
        return int(self.kind.shape[1])

    def __getitem__(self, b: int) -> ObstacleSet:
        keep = self.kind[b] != NONE
        if keep.all():
            return ObstacleSet.unchecked(self.kind[b], self.center[b], self.size[b], self.yaw[b])
        return ObstacleSet.unchecked(self.kind[b][keep], self.center[b][keep], self.size[b][keep], self.yaw[b][keep])

    @cached_property
    def bounding_radius(self) -> np.ndarray:
        return bounding_radius(self.kind, self.size)

    @cached_property
    def planar_radius(self) -> np.ndarray:
        return planar_radius(self.kind, self.size)

    @staticmethod
    def stack(sets: "list[ObstacleSet]") -> "ObstacleBatch":
        b = len(sets)
        kmax = max((len(s) for s in sets), default=0)
        kind = np.full((b, kmax), NONE, dtype=np.int8)
        center, size, yaw = np.zeros((b, kmax, 3)), np.ones((b, kmax, 3)), np.zeros((b, kmax))
        for i, s in enumerate(sets):
            n = len(s)
            kind[i, :n], center[i, :n], size[i, :n], yaw[i, :n] = s.kind, s.center, s.size, s.yaw
        return ObstacleBatch(kind, center, size, yaw)

    @staticmethod
    def repeat(obstacles: ObstacleSet, b: int) -> "ObstacleBatch":
        rep = lambda a: np.broadcast_to(a, (b,) + a.shape)  # noqa: E731 - read-only views, no copies
        return ObstacleBatch(rep(obstacles.kind), rep(obstacles.center), rep(obstacles.size), rep(obstacles.yaw))


def generators(seeds) -> list[np.random.Generator]:
    """One independent generator per context seed: np.random.default_rng(seed)."""
    return [np.random.default_rng(int(s)) for s in np.asarray(seeds, dtype=np.uint64).reshape(-1)]


def _clear_mask(center: np.ndarray, rad: np.ndarray, points: np.ndarray, clearance: np.ndarray, planar: bool) -> np.ndarray:
    """center (B, ..., 3), rad (B, ...), points (B, P, 3), clearance (P,) -> (B, ...) clear of all points."""
    ok = np.ones(rad.shape, dtype=bool)
    extra = (1,) * (rad.ndim - 1)
    for q in range(points.shape[1]):
        diff = center - points[:, q].reshape((-1,) + extra + (3,))
        d2 = np.sum(diff[..., :2] ** 2 if planar else diff**2, axis=-1)
        ok &= d2 > (clearance[q] + rad) ** 2
    return ok


def first_accepted(candidates: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """candidates (B, S, ...), ok (B, S) -> (the first accepted candidate of each row (B, ...), found (B,))."""
    first = np.argmax(ok, axis=1)
    return candidates[np.arange(candidates.shape[0]), first], ok.any(axis=1)


@dataclass(frozen=True)
class ObstacleSampler:
    """How a random obstacle set is drawn: uniform centres in a box, a shape per obstacle, uniform sizes.

    region_lo, region_hi: (3,) corners of the box the centres are drawn in (equal z for a plane).
    kinds, kind_probs: the shapes and their probabilities.
    radius: (lo, hi) for sphere and cylinder radii; half_extent: (lo, hi) for each box half extent
    in x and y; half_height: (lo, hi) for box hz and cylinder half heights (spheres ignore it).
    random_yaw: boxes get a uniform yaw in [0, pi) (else 0).
    """

    region_lo: tuple[float, float, float]
    region_hi: tuple[float, float, float]
    kinds: tuple[int, ...] = (CYLINDER, BOX)
    kind_probs: tuple[float, ...] = (0.5, 0.5)
    radius: tuple[float, float] = (0.2, 0.5)
    half_extent: tuple[float, float] = (0.15, 0.4)
    half_height: tuple[float, float] = (0.5, 0.5)
    random_yaw: bool = True

    N_UNIFORM = 8  # uniforms per candidate obstacle

    def draw(self, u: np.ndarray):
        """Candidate obstacles from uniforms u (..., 8) -> kind (...,), center (..., 3), size (..., 3), yaw (...,)."""
        lo, hi = np.asarray(self.region_lo, dtype=np.float64), np.asarray(self.region_hi, dtype=np.float64)
        cum = np.cumsum(self.kind_probs) / np.sum(self.kind_probs)
        kind = np.asarray(self.kinds, dtype=np.int8)[np.minimum(np.searchsorted(cum, u[..., 0], side="right"), len(cum) - 1)]
        center = lo + (hi - lo) * u[..., 1:4]
        (r0, r1), (e0, e1), (z0, z1) = self.radius, self.half_extent, self.half_height
        size = np.empty(u.shape[:-1] + (3,))
        is_box = kind == BOX
        size[..., 0] = np.where(is_box, e0 + (e1 - e0) * u[..., 4], r0 + (r1 - r0) * u[..., 4])
        size[..., 1] = np.where(is_box, e0 + (e1 - e0) * u[..., 5], size[..., 0])
        size[..., 2] = np.where(kind == SPHERE, size[..., 0], z0 + (z1 - z0) * u[..., 6])
        yaw = np.where(is_box, np.pi * u[..., 7], 0.0) if self.random_yaw else np.zeros(u.shape[:-1])
        return kind, center, size, yaw

    def sample_batch(
        self,
        rngs: list[np.random.Generator],
        count: int,
        keep_clear=np.zeros((0, 3)),
        clearance=(),
        *,
        planar: bool = False,
        tries: int = 4,
        max_rounds: int = 64,
    ) -> ObstacleBatch:
        """`count` obstacles per generator. An obstacle whose bounding sphere (circle if `planar`)
        comes within clearance[q] of keep_clear point q ((P, 3), or (B, P, 3) per row) is rejected
        and its slot takes the next candidate (rejection sampling per slot), so e.g. the goal stays
        reachable. Each round draws (tries, count, 8) uniforms from every row still unfilled, so a
        row's set depends on its own generator only."""
        b = len(rngs)
        points = np.asarray(keep_clear, dtype=np.float64)
        points = np.broadcast_to(points, (b,) + points.shape[-2:]) if points.ndim == 2 else points
        clearance = np.asarray(clearance, dtype=np.float64).reshape(-1)
        kind = np.full((b, count), NONE, dtype=np.int8)
        center, size, yaw = np.zeros((b, count, 3)), np.ones((b, count, 3)), np.zeros((b, count))
        todo = np.ones((b, count), dtype=bool)
        rows = np.arange(b)
        for _ in range(max_rounds):
            if rows.size == 0 or count == 0:
                return ObstacleBatch(kind, center, size, yaw)
            u = np.stack([rngs[i].random((tries, count, self.N_UNIFORM)) for i in rows]).swapaxes(1, 2)
            k, c, s, y = self.draw(u)  # (R, count, tries, ...)
            rad = planar_radius(k, s) if planar else bounding_radius(k, s)
            ok = _clear_mask(c, rad, points[rows], clearance, planar)
            first = np.argmax(ok, axis=2)
            take = ok.any(axis=2) & todo[rows]
            r_i, j_i = np.nonzero(take)
            t_i = first[r_i, j_i]
            dst = rows[r_i]
            kind[dst, j_i], center[dst, j_i] = k[r_i, j_i, t_i], c[r_i, j_i, t_i]
            size[dst, j_i], yaw[dst, j_i] = s[r_i, j_i, t_i], y[r_i, j_i, t_i]
            todo[dst, j_i] = False
            rows = rows[todo[rows].any(axis=1)]
        raise RuntimeError(f"could not place {count} obstacles clear of the keep-clear points in {max_rounds} rounds")

    def sample_streams(
        self,
        states: np.ndarray,
        count: int,
        keep_clear=np.zeros((0, 3)),
        clearance=(),
        *,
        planar: bool = False,
        tries: int = 4,
        max_rounds: int = 64,
    ) -> tuple[ObstacleBatch, np.ndarray]:
        """sample_batch for the generators whose PCG64 states are `states` (B, 4) (seeded_states), in
        compiled code: the same obstacles bit for bit, the states advanced in place as the generators'
        would be. Returns (the batch, sure (B,) bool); a row that is not sure (a clearance test within
        streams.TIE of its threshold) must be drawn again with sample_batch."""
        b = states.shape[0]
        points = np.asarray(keep_clear, dtype=np.float64)
        points = np.ascontiguousarray(np.broadcast_to(points, (b,) + points.shape[-2:]) if points.ndim == 2 else points)
        clearance = np.ascontiguousarray(clearance, dtype=np.float64).reshape(-1)
        kind = np.full((b, count), NONE, dtype=np.int8)
        center, size, yaw = np.zeros((b, count, 3)), np.ones((b, count, 3)), np.zeros((b, count))
        sure = np.ones(b, dtype=np.bool_)
        if b and count:
            lo, hi = np.asarray(self.region_lo, dtype=np.float64), np.asarray(self.region_hi, dtype=np.float64)
            cum = np.cumsum(self.kind_probs) / np.sum(self.kind_probs)
            (r0, r1), (e0, e1), (z0, z1) = self.radius, self.half_extent, self.half_height
            # The spans as the reference computes them (Python or numpy arithmetic), then used alike.
            shape = np.array([r0, r1 - r0, e0, e1 - e0, z0, z1 - z0], dtype=np.float64)
            cum, kinds, lo, span, shape, points, clearance = streams.frozen(
                np.ascontiguousarray(cum, dtype=np.float64), np.asarray(self.kinds, dtype=np.int8), lo,
                np.ascontiguousarray(hi - lo, dtype=np.float64), shape, points, clearance)
            failed = _obstacle_rows(states, count, tries, max_rounds, cum, kinds, lo, span, shape, self.random_yaw,
                                    planar, points, clearance, kind, center, size, yaw, sure)
            if failed:
                raise RuntimeError(f"could not place {count} obstacles clear of the keep-clear points in {max_rounds} rounds")
        return ObstacleBatch(kind, center, size, yaw), sure

    def sample(self, rng: np.random.Generator, count: int, keep_clear=np.zeros((0, 3)), clearance=(), *,
               planar: bool = False) -> ObstacleSet:
        """One set: exactly what sample_batch gives for this generator."""
        return self.sample_batch([rng], count, keep_clear, clearance, planar=planar)[0]


def clear_of(points: np.ndarray, radius: float, obstacles: ObstacleSet, *, planar: bool = False,
             per_obstacle: bool = False) -> np.ndarray:
    """Conservative clearance: (n,) True where a ball (disc if planar) of `radius` at each of
    points (n, 3) misses every obstacle's bounding sphere (circle). With per_obstacle: (n, K)."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if planar:
        d = np.hypot(points[:, None, 0] - obstacles.center[None, :, 0], points[:, None, 1] - obstacles.center[None, :, 1])
        ok = d > radius + obstacles.planar_radius[None]
    else:
        d = np.linalg.norm(points[:, None, :] - obstacles.center[None], axis=-1)
        ok = d > radius + obstacles.bounding_radius[None]
    return ok if per_obstacle else np.all(ok, axis=1)


def rejection_sample(
    rngs: list[np.random.Generator],
    propose: Callable[[np.ndarray], np.ndarray],
    accept: Callable[[np.ndarray, np.ndarray], np.ndarray],
    n_uniform: int,
    *,
    tries: int = 16,
    max_rounds: int = 256,
) -> np.ndarray:
    """The first accepted candidate per generator, (B, d).

    propose(u (R, tries, n_uniform)) -> candidates (R, tries, d); accept(candidates, rows (R,)) ->
    (R, tries) bool, where rows index the batch (so accept can look up each row's obstacles). Each
    round draws (tries, n_uniform) uniforms from every row still without a candidate: a row's result
    depends on its own generator only, whatever the batch."""
    b = len(rngs)
    out = None
    rows = np.arange(b)
    for _ in range(max_rounds):
        if rows.size == 0:
            return out if out is not None else np.zeros((0, 0))
        u = np.stack([rngs[i].random((tries, n_uniform)) for i in rows])
        cands = propose(u)
        chosen, found = first_accepted(cands, accept(cands, rows))
        if out is None:
            out = np.zeros((b,) + cands.shape[2:])
        out[rows[found]] = chosen[found]
        rows = rows[~found]
    raise RuntimeError(f"rejection sampling found no acceptable candidate in {max_rounds * tries} tries")


def seeded_states(seeds) -> np.ndarray:
    """(B, 4) uint64: the PCG64 state of np.random.default_rng(int(seed)) for each seed (streams.py), what
    the compiled samplers draw from and advance in place, in a row's order of draws."""
    return streams.seed_states(seeds)


def first_integers(states: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """(B,) int64: Generator.integers(lo, hi + 1) drawn first from each fresh generator of `states`
    (hi - lo < 2**32 - 1); states advanced in place."""
    if not 0 <= hi - lo < 0xFFFFFFFF:
        raise ValueError(f"first_integers: need 0 <= hi - lo < 2**32 - 1, got lo={lo}, hi={hi}")
    out = np.empty(states.shape[0], dtype=np.int64)
    _integer_rows(states, np.int64(lo), np.int64(hi), out)
    return out


def rejection_sample_streams(states: np.ndarray, lo, span, centers: np.ndarray, reach: np.ndarray, n_uniform: int, *,
                             tries: int = 16, max_rounds: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """rejection_sample, compiled, for a candidate whose position is lo + span * u[:D] (D = len(lo)),
    accepted when it clears every obstacle k of its row: reach[b, k] < 0 (none there) or the squared
    distance over the first D coordinates of centers[b, k] exceeds reach[b, k]**2 (summed in numpy's
    order). Returns (the accepted candidates' uniforms (B, n_uniform), sure (B,)); states advanced
    in place. The caller turns the uniforms into its candidates (the same elementwise arithmetic
    as for all tries, applied to the chosen ones)."""
    b = states.shape[0]
    lo = np.ascontiguousarray(lo, dtype=np.float64).reshape(-1)
    span = np.ascontiguousarray(span, dtype=np.float64).reshape(-1)
    if lo.size > min(n_uniform, 3) or span.size != lo.size:
        raise ValueError(f"rejection_sample_streams: lo {lo.shape} and span {span.shape} must name at most "
                         f"min(n_uniform, 3) = {min(n_uniform, 3)} position coordinates")
    centers = np.ascontiguousarray(centers, dtype=np.float64)
    reach = np.ascontiguousarray(reach, dtype=np.float64)
    out = np.zeros((b, n_uniform))
    sure = np.ones(b, dtype=np.bool_)
    if b and _start_rows(states, lo, span, centers, reach, n_uniform, tries, max_rounds, out, sure):
        raise RuntimeError(f"rejection sampling found no acceptable candidate in {max_rounds * tries} tries")
    return out, sure


# -- the compiled samplers (numba): one row at a time, each from its own stream ---------------------
@njit(cache=True)
def _integer_rows(states, lo, hi, out):  # pragma: no cover - compiled
    for b in range(states.shape[0]):
        out[b], st = streams.first_integer((states[b, 0], states[b, 1], states[b, 2], states[b, 3]), lo, hi)
        states[b, 0], states[b, 1], states[b, 2], states[b, 3] = st


@njit(cache=True)
def _obstacle_rows(states, count, tries, max_rounds, cum, kinds, lo, span, shape, random_yaw, planar, points,
                   clearance, kind, center, size, yaw, sure):  # pragma: no cover - compiled
    """ObstacleSampler.sample_batch, one row after the other. True if some row ran out of rounds."""
    r0, dr, e0, de, z0, dz = shape[0], shape[1], shape[2], shape[3], shape[4], shape[5]
    n_cum = cum.shape[0]
    per_try = count * 8
    u = np.empty(tries * per_try)
    todo = np.empty(count, dtype=np.bool_)
    failed = False
    for b in range(states.shape[0]):
        st = (states[b, 0], states[b, 1], states[b, 2], states[b, 3])
        todo[:] = True
        left = count
        done = False
        for _ in range(max_rounds):
            if left == 0:
                done = True
                break
            # One round: (tries, count, 8) uniforms in C order, as Generator.random((tries, count, 8)).
            for i in range(u.shape[0]):
                u[i], st = streams.next_double(st)
            for j in range(count):
                if not todo[j]:
                    continue
                for t in range(tries):
                    o = t * per_try + j * 8
                    k = 0
                    while k < n_cum and cum[k] <= u[o]:  # searchsorted(cum, u, side="right")
                        k += 1
                    kd = kinds[min(k, n_cum - 1)]
                    cx = lo[0] + span[0] * u[o + 1]
                    cy = lo[1] + span[1] * u[o + 2]
                    cz = lo[2] + span[2] * u[o + 3]
                    is_box = kd == BOX
                    s0 = e0 + de * u[o + 4] if is_box else r0 + dr * u[o + 4]
                    s1 = e0 + de * u[o + 5] if is_box else s0
                    s2 = s0 if kd == SPHERE else z0 + dz * u[o + 6]
                    if planar:
                        rad = math.hypot(s0, s1) if is_box else s0  # libm's, as np.hypot
                    elif kd == SPHERE:
                        rad = s0
                    elif is_box:
                        rad = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
                    else:
                        rad = np.sqrt(s0 * s0 + s2 * s2)
                    ok = True
                    for q in range(clearance.shape[0]):
                        dx, dy = cx - points[b, q, 0], cy - points[b, q, 1]
                        d2 = dx * dx + dy * dy
                        if not planar:
                            dz_ = cz - points[b, q, 2]
                            d2 = d2 + dz_ * dz_
                        thr = clearance[q] + rad
                        thr = thr * thr
                        if abs(d2 - thr) <= streams.TIE * thr:
                            sure[b] = False
                        if not d2 > thr:
                            ok = False
                    if ok:
                        kind[b, j] = kd
                        center[b, j, 0], center[b, j, 1], center[b, j, 2] = cx, cy, cz
                        size[b, j, 0], size[b, j, 1], size[b, j, 2] = s0, s1, s2
                        yaw[b, j] = np.pi * u[o + 7] if (random_yaw and is_box) else 0.0
                        todo[j] = False
                        left -= 1
                        break
        if not done:
            failed = True
        states[b, 0], states[b, 1], states[b, 2], states[b, 3] = st
    return failed


@njit(cache=True)
def _start_rows(states, lo, span, centers, reach, n_uniform, tries, max_rounds, out, sure):  # pragma: no cover - compiled
    """rejection_sample of positions clear of obstacles, one row after the other. True if some row ran out of rounds."""
    dims = lo.shape[0]
    n_obs = reach.shape[1]
    u = np.empty(tries * n_uniform)
    failed = False
    for b in range(states.shape[0]):
        st = (states[b, 0], states[b, 1], states[b, 2], states[b, 3])
        found = done = False
        for _ in range(max_rounds):  # the reference's loop: a row found in the last round still fails
            if found:
                done = True
                break
            for i in range(u.shape[0]):  # Generator.random((tries, n_uniform))
                u[i], st = streams.next_double(st)
            for t in range(tries):
                o = t * n_uniform
                ok = True
                for k in range(n_obs):
                    r = reach[b, k]
                    if r < 0.0:
                        continue
                    d2 = 0.0
                    for d in range(dims):
                        x = lo[d] + span[d] * u[o + d] - centers[b, k, d]
                        d2 = x * x if d == 0 else d2 + x * x
                    thr = r * r
                    if abs(d2 - thr) <= streams.TIE * thr:
                        sure[b] = False
                    if not d2 > thr:
                        ok = False
                if ok:
                    for i in range(n_uniform):
                        out[b, i] = u[o + i]
                    found = True
                    break
        if not done:
            failed = True
        states[b, 0], states[b, 1], states[b, 2], states[b, 3] = st
    return failed


@dataclass(frozen=True)
class Context:
    """One rollout's environment: start state (d,), goal position (3,), obstacles."""

    start: np.ndarray
    goal: np.ndarray
    obstacles: ObstacleSet


@dataclass(frozen=True)
class ContextBatch:
    """B contexts: start (B, d), goal (B, 3), obstacles; ctx[b] is the Context of row b."""

    start: np.ndarray
    goal: np.ndarray
    obstacles: ObstacleBatch

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def __getitem__(self, b: int) -> Context:
        return Context(start=self.start[b], goal=self.goal[b], obstacles=self.obstacles[b])


# Named static obstacle sets for figures (paper Fig. 2). Literal so a figure never changes with code
# that samples random sets. The car's: vertical prisms spanning z in [-0.5, 0.5] between a start
# region at x in [0, 2.5] and the goal at (10, 0).
_STATIC_SETS: dict[str, tuple[list[int], list[tuple[float, float, float]], list[tuple[float, float, float]], list[float]]] = {
    "car-fig2": (
        [CYLINDER, BOX, CYLINDER, CYLINDER, BOX, CYLINDER, BOX, CYLINDER, BOX, CYLINDER],
        [(3.0, 1.2, 0), (3.4, -1.4, 0), (4.6, 0.1, 0), (5.5, 2.2, 0), (6.0, -1.6, 0),
         (6.6, 0.6, 0), (7.6, 2.0, 0), (7.9, -0.5, 0), (8.8, 1.0, 0), (4.8, -2.8, 0)],
        [(0.40, 0.40, 0.5), (0.35, 0.25, 0.5), (0.45, 0.45, 0.5), (0.35, 0.35, 0.5), (0.30, 0.40, 0.5),
         (0.30, 0.30, 0.5), (0.25, 0.35, 0.5), (0.40, 0.40, 0.5), (0.20, 0.30, 0.5), (0.30, 0.30, 0.5)],
        [0.0, 0.4, 0.0, 0.0, 1.0, 0.0, 0.2, 0.0, 0.7, 0.0],
    ),
}
STATIC_SET_NAMES = tuple(_STATIC_SETS)


def static_obstacle_set(name: str) -> ObstacleSet:
    """A named, fixed obstacle set (for figures): one of STATIC_SET_NAMES."""
    if name not in _STATIC_SETS:
        raise KeyError(f"unknown static obstacle set {name!r}; known: {list(_STATIC_SETS)}")
    kind, center, size, yaw = _STATIC_SETS[name]
    return ObstacleSet(np.array(kind), np.array(center, dtype=np.float64), np.array(size, dtype=np.float64), np.array(yaw))


__all__ = [
    "NONE", "SPHERE", "BOX", "CYLINDER", "ObstacleSet", "ObstacleBatch", "ObstacleSampler",
    "Context", "ContextBatch", "generators", "bounding_radius", "planar_radius", "clear_of", "first_accepted",
    "rejection_sample", "static_obstacle_set", "STATIC_SET_NAMES", "seeded_states", "first_integers",
    "rejection_sample_streams",
]
