"""Collision checking for any vehicle body against an ObstacleSet: analytic broad phase, exact fcl narrow phase.

API (3D throughout; a planar task puts everything at z = 0 and uses rotation_z):

    Shape(kind, size)                         a body shape, same codes and size convention as
                                              contexts.ObstacleSet (SPHERE (r,r,r), BOX half
                                              extents, CYLINDER (r, r, half height) along body z)
    shape.bounding_radius                     radius of its bounding sphere about its centre
    rotation_z(yaw) -> (..., 3, 3)            rotation about world z
    broad_phase(positions (n,3), body_radius, centers (n,K,3) | (K,3), radii (n,K) | (K,))
        -> (n, K) bool                        bounding spheres overlap: never False where fcl
                                              finds contact (property-tested)
    collide(body, position (3,), rotation (3,3), obstacles, candidates=None, stats=None) -> bool
                                              exact fcl test of the body at that pose against the
                                              obstacles (or only the candidate indices)
    check_poses(body, positions (n,3), rotations (n,3,3), obstacles, stats=None) -> (n,) bool
                                              broad phase + fcl for a batch of poses; `obstacles`
                                              is one ObstacleSet for all rows or a list, one per row
    fcl_geometry(kind, size)                  the fcl shape for one obstacle or body

`stats`, when a dict, gets "fcl_calls" incremented by the number of narrow-phase pair tests, so a
benchmark can show how rarely the hot path reaches fcl. Contact means the shapes' interiors or
boundaries intersect as fcl (libccd GJK/EPA, tolerance ~1e-6 m) decides; exactly touching shapes may
go either way, so tests use a margin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import fcl
import numpy as np

from .contexts import BOX, CYLINDER, NONE, SPHERE, ObstacleSet, bounding_radius


@dataclass(frozen=True)
class Shape:
    """A body shape: kind in {SPHERE, BOX, CYLINDER}, size (3,) as in ObstacleSet."""

    kind: int
    size: tuple[float, float, float]

    def __post_init__(self) -> None:
        if self.kind not in (SPHERE, BOX, CYLINDER):
            raise ValueError(f"Shape.kind must be SPHERE, BOX or CYLINDER, got {self.kind}")
        size = tuple(float(s) for s in self.size)
        if len(size) != 3 or not all(np.isfinite(size)) or min(size) <= 0:
            raise ValueError(f"Shape.size must be 3 finite values > 0, got {self.size}")
        object.__setattr__(self, "size", size)

    @property
    def bounding_radius(self) -> float:
        return float(bounding_radius(np.array(self.kind), np.array(self.size)))


def fcl_geometry(kind: int, size) -> "fcl.CollisionGeometry":
    """The exact fcl shape (fcl boxes and cylinders take full lengths, we store halves)."""
    sx, sy, sz = (float(s) for s in size)
    if kind == SPHERE:
        return fcl.Sphere(sx)
    if kind == BOX:
        return fcl.Box(2.0 * sx, 2.0 * sy, 2.0 * sz)
    if kind == CYLINDER:
        return fcl.Cylinder(sx, 2.0 * sz)
    raise ValueError(f"no fcl geometry for shape kind {kind}")


def rotation_z(yaw) -> np.ndarray:
    """(..., 3, 3) rotation by `yaw` about world z."""
    if np.ndim(yaw) == 0:  # the hot case (one pose per fcl query): no stacking
        c, s = math.cos(float(yaw)), math.sin(float(yaw))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def broad_phase(positions, body_radius: float, centers, radii) -> np.ndarray:
    """(n, K) True where the body's bounding sphere at positions (n, 3) overlaps an obstacle's.

    Touching counts as overlap (<=) so the test is conservative; padded (NONE) obstacles must be
    given radius < 0 (or be filtered by the caller) to be skipped."""
    positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    centers = np.asarray(centers, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    if centers.ndim == 2:
        centers, radii = centers[None], radii[None]
    d2 = np.sum((positions[:, None, :] - centers) ** 2, axis=-1)
    reach = body_radius + radii
    return (reach >= 0.0) & (d2 <= reach * reach)


def _obstacle_object(obstacles: ObstacleSet, j: int) -> "fcl.CollisionObject":
    kind = int(obstacles.kind[j])
    geom = fcl_geometry(kind, obstacles.size[j])
    rot = rotation_z(obstacles.yaw[j]) if kind == BOX else np.eye(3)
    return fcl.CollisionObject(geom, fcl.Transform(rot, obstacles.center[j]))


def collide(body: Shape, position, rotation, obstacles: ObstacleSet, candidates=None, stats: dict | None = None) -> bool:
    """Exact test (fcl) of `body` at (position (3,), rotation (3, 3)) against obstacles[candidates]."""
    index = range(len(obstacles)) if candidates is None else candidates
    body_obj = None
    request = fcl.CollisionRequest()
    for j in index:
        j = int(j)
        if obstacles.kind[j] == NONE:
            continue
        if body_obj is None:
            body_obj = fcl.CollisionObject(
                fcl_geometry(body.kind, body.size),
                fcl.Transform(np.asarray(rotation, dtype=np.float64), np.asarray(position, dtype=np.float64)),
            )
        if stats is not None:
            stats["fcl_calls"] = stats.get("fcl_calls", 0) + 1
        if fcl.collide(body_obj, _obstacle_object(obstacles, j), request, fcl.CollisionResult()) > 0:
            return True
    return False


def check_poses(body: Shape, positions, rotations, obstacles, stats: dict | None = None) -> np.ndarray:
    """(n,) collision flags for n body poses; broad phase first, fcl only for overlapping pairs."""
    positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    n = positions.shape[0]
    per_row = isinstance(obstacles, (list, tuple))
    if per_row and len(obstacles) != n:
        raise ValueError(f"check_poses: {n} poses but {len(obstacles)} obstacle sets")
    out = np.zeros(n, dtype=bool)
    if per_row:
        for i in range(n):
            obs = obstacles[i]
            cand = np.flatnonzero(broad_phase(positions[i], body.bounding_radius, obs.center, obs.bounding_radius)[0])
            out[i] = cand.size > 0 and collide(body, positions[i], rotations[i], obs, cand, stats)
        return out
    cand = broad_phase(positions, body.bounding_radius, obstacles.center, obstacles.bounding_radius)
    for i in np.flatnonzero(cand.any(axis=1)):
        out[i] = collide(body, positions[i], rotations[i], obstacles, np.flatnonzero(cand[i]), stats)
    return out


__all__ = ["Shape", "fcl_geometry", "rotation_z", "broad_phase", "collide", "check_poses"]
