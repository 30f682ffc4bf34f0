"""The controller's parts, chosen once from its configuration: a safety option is which parts are composed.

costs       PoseTracking, DecayRateCost
barriers    by obstacle shape: "sphere" -> SphereBarrier, or PathBarrier with obstacle_lookahead_s > 0;
"capsule" -> CapsuleBarrier; each on the barrier points or, robot_model = "body", on the link capsules
limits      JointBox (joint_stop_s), VelocityBox, AccelerationBox (with an acceleration limit),
DecayRateBox (the kind's bounds; gamma_floor_inside)
fallback    braking (the paper's), and with fallback = "least-violation" SoftBarriers: the barrier rows
take priced slacks, so the step's one QP is feasible and its minimiser breaks them least
gate        wait_for_obstacles: hold still while obstacles lack an estimate
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from fasm.controller.barriers import Barrier, CapsuleBarrier, PathBarrier, SphereBarrier
from fasm.controller.costs import DecayRateCost, PoseTracking
from fasm.controller.fallbacks import Braking, SoftBarriers
from fasm.controller.layout import ProblemLayout
from fasm.controller.limits import AccelerationBox, DecayRateBox, JointBox, VelocityBox
from fasm.controller.qp import DenseQP
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError


@dataclass(frozen=True)
class Parts:
    """Everything a step's QP is made of, and what the step does without a solution."""

    layout: ProblemLayout
    ts_s: float
    d_min_m: float
    tracking: PoseTracking
    decay_rates: DecayRateCost
    barriers: Mapping[str, Barrier]
    joint_box: JointBox
    velocity_box: VelocityBox
    acceleration: AccelerationBox | None
    decay_rate_box: DecayRateBox
    braking: Braking
    wait_for_obstacles: bool
    soft_barriers: SoftBarriers | None  # fallback = "soft-barriers": the barrier rows take slacks

    @property
    def accel_step_rad_s(self) -> float:
        """The largest change of a command per step [rad/s]; inf without an acceleration limit."""
        return np.inf if self.acceleration is None else self.acceleration.step_rad_s

    def barrier(self, shape: str) -> Barrier:
        """The barrier of an obstacle shape."""
        try:
            return self.barriers[shape]
        except KeyError:
            raise ConfigError(f"obstacle shape {shape!r} has no barrier; the shapes are {', '.join(self.barriers)}") from None

    def template(self) -> DenseQP:
        """New QP arrays with the rows and bounds that do not change from step to step written in; the barrier rows
        bind nothing (zeros, -inf) until a step writes them."""
        lay = self.layout
        H = np.zeros((lay.n, lay.n))
        gammas = slice(lay.n_u, lay.slack0)
        H[gammas, gammas] = np.diag(self.decay_rates.diagonal(lay))
        qp = DenseQP(H, np.zeros(lay.n), np.zeros((lay.m, lay.n)), np.full(lay.m, -np.inf), np.full(lay.m, np.inf),
                     np.empty(lay.n), np.empty(lay.n))
        self.joint_box.constant(lay, qp)
        if self.acceleration is not None:
            self.acceleration.constant(lay, qp)
        self.velocity_box.constant(lay, qp)
        self.decay_rate_box.constant(lay, qp)
        if self.soft_barriers is not None:
            self.soft_barriers.constant(lay, qp)
        return qp


def compose(config: MPCConfig, n_points: int) -> Parts:
    """The parts of a controller of this configuration for a robot of `n_points` barrier elements: its points, or
    with robot_model = "body" its capsules."""
    if config.accel_limit_from_plant:  # only a scenario knows its plant: Scenario.controller_settings resolves it
        raise ConfigError("accel_limit_from_plant is set: build the controller from Scenario.controller_settings(), "
                          "which gives it the plant's acceleration cap, or set accel_limit_rad_s2 yourself")
    accel = config.accel_limit_rad_s2
    soft = SoftBarriers() if config.fallback == "soft-barriers" else None
    layout = ProblemLayout(config.horizon, n_points, config.max_obstacles, accel is not None,
                           0 if soft is None else SoftBarriers.n_slack)
    body = config.robot_model == "body"
    sphere = (PathBarrier(config.obstacle_lookahead_s, on_body=body) if config.obstacle_lookahead_s > 0
              else SphereBarrier(on_body=body))
    return Parts(
        layout=layout,
        ts_s=config.ts_s,
        d_min_m=config.d_min_m,
        tracking=PoseTracking.from_config(config),
        decay_rates=DecayRateCost.from_config(config),
        barriers={"sphere": sphere, "capsule": CapsuleBarrier(on_body=body)},
        joint_box=JointBox.from_config(config),
        velocity_box=VelocityBox(config.u_max_rad_s),
        acceleration=None if accel is None else AccelerationBox(accel * config.ts_s),
        decay_rate_box=DecayRateBox.from_config(config),
        braking=Braking(accel, config.ts_s, config.u_max_rad_s),
        wait_for_obstacles=config.wait_for_obstacles,
        soft_barriers=soft,
    )

