"""Every Zenoh key expression of FASM, namespaced by robot so that several arms can share one router.

fasm/<robot>/state/joints                    JointState               plant -> all
fasm/<robot>/cmd/joint_velocity              JointVelocityCommand     controller -> plant
fasm/<robot>/reference/pose                  ReferencePose            task -> controller
fasm/<robot>/obstacles/measurement/<id>      ObstacleMeasurement      sensor -> observer
fasm/<robot>/obstacles/estimate/<id>         ObstacleEstimateMessage  observer -> controller
fasm/<robot>/lockstep/estimate_held          ObstacleEstimateMessage  controller -> sim (lockstep only)
fasm/<robot>/diagnostics/controller          ControllerDiagnostics    controller -> recorder
fasm/<robot>/sim/truth                       PlantTruth               sim -> recorder
fasm/<robot>/status/<service>                ServiceStatus            every service
fasm/<robot>/alive/<service>                 liveliness token         every service
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from fasm.errors import ConfigError

ROBOT_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot's stack (`robot` names the arm; a letter, then letters, digits, - or _)."""

    robot: str = "ur5"

    def __post_init__(self) -> None:
        if not ROBOT_NAME.match(self.robot):
            raise ConfigError(f"robot name {self.robot!r}: use letters, digits, '-' and '_' only (it is a key chunk)")

    @property
    def root(self) -> str:
        return f"fasm/{self.robot}"

    @property
    def joint_state(self) -> str:
        return f"{self.root}/state/joints"

    @property
    def command(self) -> str:
        return f"{self.root}/cmd/joint_velocity"

    @property
    def reference(self) -> str:
        return f"{self.root}/reference/pose"

    def measurement(self, obstacle_id: int | str = "*") -> str:
        return f"{self.root}/obstacles/measurement/{obstacle_id}"

    def estimate(self, obstacle_id: int | str = "*") -> str:
        return f"{self.root}/obstacles/estimate/{obstacle_id}"

    @property
    def estimate_held(self) -> str:
        """Lockstep: the controller echoes each estimate it has stored, so the sim sends the next state only once
        the controller holds the estimate (the observer -> controller and sim -> controller paths are not ordered)."""
        return f"{self.root}/lockstep/estimate_held"

    @property
    def diagnostics(self) -> str:
        return f"{self.root}/diagnostics/controller"

    @property
    def truth(self) -> str:
        return f"{self.root}/sim/truth"

    def status(self, service: str = "*") -> str:
        return f"{self.root}/status/{service}"

    def alive(self, service: str = "*") -> str:
        return f"{self.root}/alive/{service}"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"
