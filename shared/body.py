"""The UR5's body as capsules: each moving link's collision geometry in its own frame, and the tool's at the flange.

A capsule is a segment [start, end] in its link's frame and a radius: the points within `radius_m` of the segment.
Each link's capsule holds the convex hull of its collision mesh in the example-robot-data wheel (the geometry MuJoCo
measures, `fasm.sim.body_clearance`), so a capsule kept clear keeps the link clear; `fasm body` refits them from the
meshes and prints the volume each adds (tests/test_body.py: every mesh vertex inside). `base_link` is not among
them: no joint moves it, so no command can keep it clear (a collision with it is reported, not avoided).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasm.errors import ConfigError

TOOL_FRAME = "tool0"  # the flange: z out of it


@dataclass(frozen=True)
class LinkCapsule:
    """The points within `radius_m` of the segment [start_m, end_m], both in the frame of `link` [m]."""

    link: str
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float

    @property
    def length_m(self) -> float:
        """The segment's length [m]."""
        return float(np.linalg.norm(np.subtract(self.end_m, self.start_m)))

    @property
    def volume_m3(self) -> float:
        """The volume, pi r^2 L + 4/3 pi r^3 [m^3]."""
        r = self.radius_m
        return float(np.pi * r * r * self.length_m + 4.0 / 3.0 * np.pi * r**3)


# One capsule per moving link, fitted by `fasm body` (evaluation/body_fit.py: the least volume holding the link
# mesh's convex hull), rounded outwards to 0.1 mm.
UR5_LINK_CAPSULES = (
    LinkCapsule("shoulder_link", (-0.0003, 0.0005, -0.0088), (0.0, 0.0134, 0.0), 0.0818),
    LinkCapsule("upper_arm_link", (-0.0004, -0.0049, -0.0003), (-0.0002, -0.0051, 0.4249), 0.0842),
    LinkCapsule("forearm_link", (0.0004, -0.0001, 0.3875), (-0.0003, 0.0285, 0.0), 0.0645),
    LinkCapsule("wrist_1_link", (-0.0004, 0.0889, -0.0094), (0.0005, 0.0906, 0.0077), 0.0565),
    LinkCapsule("wrist_2_link", (-0.0001, -0.0087, 0.0906), (-0.0001, 0.0073, 0.0926), 0.0567),
    LinkCapsule("wrist_3_link", (-0.0003, 0.0619, 0.0032), (0.0, 0.0610, -0.0002), 0.0401),
)
END_LINK = "wrist_3_link"  # the end effector's link: its capsule is the end element without a tool
FIXED_LINKS = ("base_link",)  # links no joint moves
# Links no motion moves out of an obstacle's way: the base, and the shoulder, which only spins about the pan axis. A
# collision with one of them is reported as such (the metrics' collided_fixed_link).
IN_PLACE_LINKS = (*FIXED_LINKS, "shoulder_link")


def tool_capsule(length_m: float, radius_m: float) -> LinkCapsule | None:
    """A tool or gripper at the flange: from tool0's origin `length_m` along its z, of radius `radius_m` [m]; None for
    no tool (both 0)."""
    if not (np.isfinite(length_m) and np.isfinite(radius_m) and length_m >= 0 and radius_m >= 0):
        raise ConfigError(f"tool_length_m={length_m!r}, tool_radius_m={radius_m!r}: expected lengths of 0 m or more")
    if length_m == 0 and radius_m == 0:
        return None
    return LinkCapsule(TOOL_FRAME, (0.0, 0.0, 0.0), (0.0, 0.0, float(length_m)), float(radius_m))


def body_capsules(tool_length_m: float = 0.0, tool_radius_m: float = 0.0) -> tuple[LinkCapsule, ...]:
    """The capsules the body model's barriers keep clear, the end element first (the tool's, or else wrist_3's: its
    decay rate is gamma_e), then the other links from the shoulder outwards."""
    tool = tool_capsule(tool_length_m, tool_radius_m)
    links = {c.link: c for c in UR5_LINK_CAPSULES}
    if tool is not None:
        return (tool, *UR5_LINK_CAPSULES)
    return (links[END_LINK], *(c for c in UR5_LINK_CAPSULES if c.link != END_LINK))


def capsule_distance(points: np.ndarray, capsule: LinkCapsule) -> np.ndarray:
    """Signed distance (...,) [m] of points (..., 3) in the capsule's link frame to its surface (< 0 inside)."""
    a, b = np.asarray(capsule.start_m), np.asarray(capsule.end_m)
    d = b - a
    length2 = float(d @ d)
    t = np.zeros(points.shape[:-1]) if length2 == 0 else np.clip(((points - a) @ d) / length2, 0.0, 1.0)
    return np.linalg.norm(points - (a + t[..., None] * d), axis=-1) - capsule.radius_m
