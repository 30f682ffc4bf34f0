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
