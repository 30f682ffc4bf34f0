"""`fasm body`: the body model's capsules fitted to the UR5's collision meshes, and what each adds to its link.

For each moving link, the capsule of least volume that holds the convex hull of its collision mesh (the geometry
MuJoCo measures): the segment's ends by Nelder-Mead from the hull's principal axis, the radius the farthest hull
vertex from the segment. Reads the meshes of the example-robot-data wheel (binary STL).
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fasm.body import UR5_LINK_CAPSULES, LinkCapsule, capsule_distance
from fasm.errors import ModelError
from fasm.robot import example_robot_data_dir, ur5_urdf_path

MESH_PREFIX = "package://example-robot-data/robots/"


def collision_mesh_files() -> dict[str, Path]:
    """Each link's collision mesh in the URDF of the example-robot-data wheel (the meshes sit at their links'
    origins: the URDF gives no collision origin)."""
    root = ET.parse(ur5_urdf_path()).getroot()
    meshes: dict[str, Path] = {}
    for link in root.findall("link"):
        for collision in link.findall("collision"):
            mesh = collision.find("geometry/mesh")
            if mesh is None:
                continue
            origin = collision.find("origin")
            if origin is not None and (origin.get("xyz", "0 0 0").split() != ["0", "0", "0"]
                                       or origin.get("rpy", "0 0 0").split() != ["0", "0", "0"]):
                raise ModelError(f"{ur5_urdf_path()}: link {link.get('name')}'s collision mesh has an origin; "
                                 "expected none (the fit reads meshes at their links' origins)")
            meshes[str(link.get("name"))] = example_robot_data_dir() / mesh.get("filename", "").removeprefix(MESH_PREFIX)
    return meshes


def stl_triangles(path: Path) -> np.ndarray:
    """The triangles (T, 3, 3) [m] of a binary STL file."""
    data = path.read_bytes()
    if len(data) < 84:
        raise ModelError(f"{path} is no binary STL file (shorter than its 84-byte header)")
    (count,) = struct.unpack("<I", data[80:84])
    if len(data) < 84 + 50 * count:
        raise ModelError(f"{path}: its header announces {count} triangles, the file holds fewer (not a binary STL?)")
    record = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
    return np.frombuffer(data[84 : 84 + 50 * count], dtype=record)["vertices"].astype(float)


def mesh_vertices(link: str) -> np.ndarray:
    """The distinct vertices (V, 3) [m] of a link's collision mesh, in the link's frame."""
    files = collision_mesh_files()
    if link not in files:
        raise ModelError(f"link {link!r} has no collision mesh; the links with one are {', '.join(files)}")
    return np.unique(stl_triangles(files[link]).reshape(-1, 3), axis=0)


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    length2 = float(d @ d)
    t = np.zeros(len(points)) if length2 <= 1e-18 else np.clip(((points - a) @ d) / length2, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


def _volume(a: np.ndarray, b: np.ndarray, r: float) -> float:
    return float(np.pi * r * r * np.linalg.norm(b - a) + 4.0 / 3.0 * np.pi * r**3)


def fit_capsule(link: str, points: np.ndarray) -> LinkCapsule:
    """The least-volume capsule holding `points` (V, 3) [m] (those of a convex hull: their capsule holds the hull),
    rounded outwards to 0.1 mm."""
    from scipy.optimize import minimize
    from scipy.spatial import ConvexHull

    hull = points[ConvexHull(points).vertices]
    centre = hull.mean(axis=0)
    axis = np.linalg.svd(hull - centre, full_matrices=False)[2][0]
    along = (hull - centre) @ axis

    def volume(x: np.ndarray) -> float:
        return _volume(x[:3], x[3:], float(_segment_distance(hull, x[:3], x[3:]).max()))

    best = None
    for shrink in (0.0, 0.3, 0.6, 0.9):  # starts from a sphere to the hull's full length
        x0 = np.r_[centre + axis * along.min() * shrink, centre + axis * along.max() * shrink]
        for _ in range(2):
            x0 = minimize(volume, x0, method="Nelder-Mead", options={"maxiter": 20000, "xatol": 1e-7, "fatol": 1e-13}).x
        if best is None or volume(x0) < volume(best):
            best = x0
    assert best is not None
    a, b = np.round(best[:3], 4), np.round(best[3:], 4)
    radius = float(np.ceil(_segment_distance(hull, a, b).max() * 1e4) / 1e4)
    return LinkCapsule(link, tuple(float(v) for v in a), tuple(float(v) for v in b), radius)  # type: ignore[arg-type]


@dataclass(frozen=True)
class CapsuleFit:
    """One link's capsule against its mesh: the mesh's convex-hull volume, the capsule's, and the vertex farthest
    inside the capsule's surface (a negative distance: every vertex is inside)."""

    capsule: LinkCapsule
    hull_volume_m3: float
    max_vertex_distance_m: float

    @property
    def overhead(self) -> float:
        """The capsule's volume beyond the hull's, as a fraction of the hull's."""
        return self.capsule.volume_m3 / self.hull_volume_m3 - 1.0


def check_capsules(capsules: tuple[LinkCapsule, ...] = UR5_LINK_CAPSULES) -> list[CapsuleFit]:
    """Each capsule against its link's mesh."""
    from scipy.spatial import ConvexHull

    out = []
    for capsule in capsules:
        vertices = mesh_vertices(capsule.link)
        out.append(CapsuleFit(capsule, float(ConvexHull(vertices).volume),
                              float(capsule_distance(vertices, capsule).max())))
    return out


def fit_ur5() -> tuple[LinkCapsule, ...]:
    """The capsules of every moving link, fitted anew from the meshes."""
    return tuple(fit_capsule(c.link, mesh_vertices(c.link)) for c in UR5_LINK_CAPSULES)


def sphere_set(capsules: tuple[LinkCapsule, ...], grow: float) -> tuple[LinkCapsule, ...]:
    """The sphere set (cuRobo's body model) that holds each capsule: spheres of radius grow r centred along its
    axis, spaced 2 r sqrt(grow^2 - 1) so that their union holds the capsule, each a capsule of zero length."""
    out = []
    for c in capsules:
        a, b = np.asarray(c.start_m), np.asarray(c.end_m)
        spacing = 2.0 * c.radius_m * np.sqrt(grow * grow - 1.0)
        count = int(np.ceil(float(np.linalg.norm(b - a)) / spacing)) + 1
        for t in np.linspace(0.0, 1.0, count):
            centre = tuple(float(v) for v in a + t * (b - a))
            out.append(LinkCapsule(c.link, centre, centre, c.radius_m * grow))  # type: ignore[arg-type]
    return tuple(out)


def union_volume_m3(shapes: tuple[LinkCapsule, ...], samples: int = 200_000, seed: int = 0) -> float:
    """The volume [m^3] of the union of the capsules of each link, summed over the links (Monte Carlo in each
    link's bounding box, `samples` points a link; 1 % of the volume at the default)."""
    rng = np.random.default_rng(seed)
    total = 0.0
    for link in dict.fromkeys(c.link for c in shapes):
        own = [c for c in shapes if c.link == link]
        lo = np.min([np.minimum(c.start_m, c.end_m) - c.radius_m for c in own], axis=0)
        hi = np.max([np.maximum(c.start_m, c.end_m) + c.radius_m for c in own], axis=0)
        points = rng.uniform(lo, hi, (samples, 3))
        inside = np.zeros(samples, dtype=bool)
        for c in own:
            inside |= capsule_distance(points, c) <= 0.0
        total += float(inside.mean() * np.prod(hi - lo))
    return total


def compare_sphere_sets(grows: tuple[float, ...] = (1.05, 1.1, 1.2), steps: int = 300) -> list[dict]:
    """The capsules against sphere sets that hold them: elements, barrier rows and variables of the N = 5 QP with
    three obstacles, the union's volume, and the controller step [ms] (median, p99) on one state with three
    obstacles near the forearm, wrist_1 and wrist_3, the recommended options on."""
    import time

    from fasm.body import body_capsules
    from fasm.controller.mpc import FasmController, Reference
    from fasm.controller_config import MPCConfig
    from fasm.obstacle import ObstacleEstimate
    from fasm.robot import ur5

    config = MPCConfig(horizon=5, max_obstacles=3, robot_model="body", fallback="least-violation",
                       accel_limit_rad_s2=4.0, gamma_floor_inside=0.5, obstacle_lookahead_s=3.0)
    q = np.array([0.0, -1.2, 1.5, -1.9, -1.57, -1.0])
    capsules = body_capsules()
    rows = []
    for name, shapes in [("capsules", capsules)] + [(f"spheres, radius x {g:g}", sphere_set(capsules, g)) for g in grows]:
        robot = ur5(capsules=shapes)
        controller = FasmController(config, robot)
        kin = ur5().kinematics(q)
        obstacles = [ObstacleEstimate(i, 0.0, np.vstack([kin.segments_W[k].mean(axis=0) + (0.18, 0.05 * i, 0.0),
                                                         (-0.1, 0.0, 0.0), np.zeros(3)]), 0.04, 0.08, 0.04)
                     for i, k in enumerate((3, 4, 0))]
        reference = Reference(kin.ee_pos_W + (0.1, 0.1, 0.0), kin.ee_quat_wxyz)
        for _ in range(30):  # warm: the kernels compiled, the solver's working set settled
            controller.step(q, reference, obstacles, 0.0)
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            controller.step(q, reference, obstacles, 0.0)
            times.append(1e3 * (time.perf_counter() - t0))
        layout = controller.layout
        rows.append({"body": name, "elements": len(shapes), "barrier_rows": layout.n_cbf_rows, "variables": layout.n,
                     "volume_l": 1e3 * union_volume_m3(shapes), "step_median_ms": float(np.median(times)),
                     "step_p99_ms": float(np.percentile(times, 99))})
    return rows
