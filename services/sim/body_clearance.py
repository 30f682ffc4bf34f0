"""The clearance of the arm's body: the signed distance between the UR5's collision meshes (as MuJoCo's convex
hulls, the sim's own geometry: `ur5_model`) and each obstacle, over a batch of configurations, and the link that
came closest.

Most geom pairs are pruned by an exact lower bound from each geom's bounding sphere (centre `geom_xpos`, radius
`geom_rbound`, which contains the whole hull): for an obstacle of radius R around the axis A (a sphere's centre, a
capsule's segment), d(geom, obstacle) >= dist(geom_xpos, A) - rbound - R. The pairs of a batch (substep, geom) are
visited in increasing bound, and `mj_geomDistance` is called only while the bound is below the smallest distance
found so far, so the minimum and its link equal those of every pair measured.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import mujoco
import numpy as np

from fasm.body import IN_PLACE_LINKS
from fasm.errors import ConfigError
from fasm.obstacle import obstacle_distance
from fasm.robot import JOINT_NAMES
from fasm.scenario import ObstacleSettings
from fasm.sim.mujoco_plant import ur5_model

_FAR_M = 1e6  # mj_geomDistance's cutoff [m]: none, every distance is measured


class Poses(NamedTuple):
    """The geoms' placements in W over a batch of S configurations: robot (S, G, 3) and (S, G, 9), obstacles
    (S, M, 3) and (S, M, 9) (MuJoCo's row-major rotation matrices)."""

    robot_pos_W: np.ndarray
    robot_mat_W: np.ndarray
    obstacle_pos_W: np.ndarray
    obstacle_mat_W: np.ndarray


class BodyClearance(NamedTuple):
    """Per obstacle (M,): the smallest signed distance [m] between the arm's body and its surface (negative:
    penetration depth), the link of that minimum, and the batch index (substep) where it occurred."""

    distance_m: np.ndarray
    link: tuple[str, ...]
    substep: np.ndarray


class BodyClearanceMeter:
    """Measures the body's clearance to the obstacles of one scenario (spheres, or capsules of constant half-axis).

    Holds the compiled model and one MjData as scratch space; each result is a function of the arguments alone.
    """

    def __init__(self, obstacle_radii_m: Sequence[float], obstacle_half_axes_m: Sequence[Sequence[float]] = ()) -> None:
        radii = tuple(float(r) for r in obstacle_radii_m)
        if any(not np.isfinite(r) or r <= 0.0 for r in radii):
            raise ConfigError(f"obstacle_radii_m must be positive finite radii [m], got {list(radii)}")
        half_axes = tuple(tuple(float(x) for x in a) for a in obstacle_half_axes_m)
        if len(half_axes) > len(radii) or any(len(a) not in (0, 3) for a in half_axes):
            raise ConfigError(f"obstacle_half_axes_m must give each obstacle () (a sphere) or a 3-vector [m] (a "
                              f"capsule's half-axis in W), at most one per radius, got {list(half_axes)}")
        self.radii_m = np.array(radii)
        self.half_axes_W: tuple[np.ndarray | None, ...] = tuple(
            np.asarray(half_axes[i]) if i < len(half_axes) and half_axes[i] and np.linalg.norm(half_axes[i]) > 1e-9
            else None for i in range(len(radii)))
        self.model = ur5_model(radii, half_axes)
        self._data = mujoco.MjData(self.model)
        d = self._data  # views into its buffers, taken once (each attribute access builds a new array)
        self._qpos, self._mocap_pos, self._xpos, self._xmat = d.qpos, d.mocap_pos, d.geom_xpos, d.geom_xmat
        m = self.model
        self.robot_geoms = np.flatnonzero(m.body_mocapid[m.geom_bodyid] < 0)
        self.obstacle_geoms = np.array([m.geom(f"obstacle_{i}").id for i in range(len(radii))], dtype=int)
        self.geom_links = tuple(m.body(int(m.geom_bodyid[g])).name for g in self.robot_geoms)
        self.links = tuple(dict.fromkeys(self.geom_links))
        self.fixed_links = tuple(link for link in IN_PLACE_LINKS if link in self.links)
        self._rbound_m = m.geom_rbound[self.robot_geoms].copy()

    @classmethod
    def for_obstacles(cls, obstacles: Sequence[ObstacleSettings]) -> BodyClearanceMeter:
        """The meter of a scenario's obstacles."""
        return cls(tuple(o.radius_m for o in obstacles),
                   tuple(tuple(o.half_axis_m) if o.half_axis_W is not None else () for o in obstacles))

    def poses(self, q_rad: np.ndarray, centres_W: np.ndarray) -> Poses:
        """The geoms' placements for joint angles (S, 6) or (6,) [rad] and obstacle centres (S, M, 3) or (M, 3) [m]."""
        q = np.asarray(q_rad, dtype=float)
        q = q[None] if q.ndim == 1 else q
        M = len(self.radii_m)
        c = np.asarray(centres_W, dtype=float).reshape(-1, M, 3) if M else np.zeros((len(q), 0, 3))
        if q.ndim != 2 or q.shape[1] != len(JOINT_NAMES) or len(c) != len(q):
            raise ConfigError(f"q_rad must be (S, {len(JOINT_NAMES)}) joint angles and centres_W (S, {M}, 3) obstacle "
                              f"centres of the same S, got {q.shape} and {np.shape(centres_W)}")
        if not (np.isfinite(q).all() and np.isfinite(c).all()):
            raise ConfigError("q_rad and centres_W must be finite")
        m, d = self.model, self._data
        S = len(q)
        xpos, xmat = np.empty((S, m.ngeom, 3)), np.empty((S, m.ngeom, 9))
        for s in range(S):
            self._qpos[:] = q[s]
            if M:
                self._mocap_pos[:] = c[s]
            mujoco.mj_kinematics(m, d)
            xpos[s], xmat[s] = self._xpos, self._xmat
        r, o = self.robot_geoms, self.obstacle_geoms
        return Poses(xpos[:, r], xmat[:, r], xpos[:, o], xmat[:, o])

    def lower_bounds(self, poses: Poses) -> np.ndarray:
        """The bounding-sphere lower bound (S, M, G) [m] of every (substep, obstacle, robot geom) distance."""
        S, G = poses.robot_pos_W.shape[:2]
        lb = np.empty((S, len(self.radii_m), G))
        for i, (radius, axis) in enumerate(zip(self.radii_m, self.half_axes_W)):
            lb[:, i] = obstacle_distance(poses.robot_pos_W, poses.obstacle_pos_W[:, i, None, :], axis) - self._rbound_m - radius
        return lb

    def distance(self, poses: Poses, substep: int, obstacle: int, geom_index: int) -> float:
        """mj_geomDistance [m] of robot geom `geom_index` (into robot_geoms) and an obstacle at one substep."""
        g, o = int(self.robot_geoms[geom_index]), int(self.obstacle_geoms[obstacle])
        self._xpos[g], self._xmat[g] = poses.robot_pos_W[substep, geom_index], poses.robot_mat_W[substep, geom_index]
        self._xpos[o], self._xmat[o] = poses.obstacle_pos_W[substep, obstacle], poses.obstacle_mat_W[substep, obstacle]
        return float(mujoco.mj_geomDistance(self.model, self._data, g, o, _FAR_M, None))

    def _paths(self, poses: Poses) -> tuple[np.ndarray, np.ndarray]:
        """How far, at most, any point of each robot geom's bounding sphere (S, G) and each obstacle (S, M) [m] has
        moved from substep 0, along the batch: the sum of the centre's shifts and rbound times the rotations'
        (a Frobenius norm bounds the spectral one). Two substeps' difference bounds the motion between them."""
        shift = np.linalg.norm(np.diff(poses.robot_pos_W, axis=0), axis=-1)
        turn = np.linalg.norm(np.diff(poses.robot_mat_W, axis=0), axis=-1) * self._rbound_m
        robot = np.concatenate([np.zeros((1, shift.shape[1])), np.cumsum(shift + turn, axis=0)])
        moves = np.linalg.norm(np.diff(poses.obstacle_pos_W, axis=0), axis=-1)
        return robot, np.concatenate([np.zeros((1, moves.shape[1])), np.cumsum(moves, axis=0)])

    def clearance(self, poses: Poses, links: Sequence[str] | None = None, distmax_m: float = np.inf) -> BodyClearance:
        """The batch's minimum per obstacle over the geoms of `links` (None: every link), pruned by the bounds; where
        every distance is at least `distmax_m`, distmax_m and no link ("") (a verdict that needs only the sign, as
        distmax_m = 0, then costs no measurement unless a bound is below it).

        The pair of smallest bound is measured next, until no bound is below the smallest distance found. A
        distance d measured at substep s also bounds the same geom at every substep s': d(s') >= d(s) - (how far
        any point of its bounding sphere and the obstacle moved between them, `_paths`), which prunes most
        substeps of a batch (nearly the same pose) after a few measurements."""
        if links is None:
            geoms = np.arange(len(self.robot_geoms))
        else:
            unknown = sorted(set(links) - set(self.links))
            if unknown:
                raise ConfigError(f"unknown links {unknown}: the UR5's links with collision geometry are {list(self.links)}")
            geoms = np.array([i for i, name in enumerate(self.geom_links) if name in links], dtype=int)
        M = len(self.radii_m)
        dist, sub, names = np.full(M, float(distmax_m)), np.zeros(M, dtype=int), [""] * M
        if not M or not len(geoms):
            return BodyClearance(dist, tuple(names), sub)
        lb = self.lower_bounds(poses)[:, :, geoms]  # (S, M, g)
        robot_path, obstacle_path = self._paths(poses)
        n = len(geoms)
        for i in range(M):
            bound = lb[:, i].reshape(-1)  # (S * g,), a copy; +inf once measured
            while True:
                k = int(np.argmin(bound))
                if bound[k] >= dist[i]:
                    break
                s, j = divmod(k, n)
                g = int(geoms[j])
                value = self.distance(poses, s, i, g)  # uncapped: it bounds the other substeps
                moved = np.abs(robot_path[:, g] - robot_path[s, g]) + np.abs(obstacle_path[:, i] - obstacle_path[s, i])
                column = bound[j::n]
                np.maximum(column, value - moved, out=column)
                bound[k] = np.inf
                if value < dist[i]:
                    dist[i], sub[i], names[i] = value, s, self.geom_links[g]
        return BodyClearance(dist, tuple(names), sub)

    def measure(self, q_rad: np.ndarray, centres_W: np.ndarray, links: Sequence[str] | None = None,
                distmax_m: float = np.inf) -> BodyClearance:
        """The minimum over a batch of joint angles (S, 6) and obstacle centres (S, M, 3) (or a single (6,), (M, 3))."""
        return self.clearance(self.poses(q_rad, centres_W), links, distmax_m)
