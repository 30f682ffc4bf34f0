"""The emulated arm: six joints under joint-velocity control, qd following its target under a bounded acceleration,
with the UR5's joint limits, its top joint speed and the speed slider's scaling."""

from __future__ import annotations

import math

UR5_JOINT_LIMIT_RAD = 2.0 * math.pi
UR5_MAX_JOINT_SPEED = (math.pi, math.pi, math.pi, math.pi, math.pi, math.pi)  # rad/s
STOP_DECELERATION = 20.0  # rad/s^2, a protective (category 2) stop
DEFAULT_Q = (0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0)


class Arm:
    """Six joints under joint-velocity control: qd follows a target with a bounded acceleration."""

    def __init__(self, q0=DEFAULT_Q) -> None:
        self.q = [float(x) for x in q0]
        self.qd = [0.0] * 6
        self.qdd = [0.0] * 6
        self.qd_target = [0.0] * 6
        self.acceleration = 1.4  # rad/s^2
        self.speed_scaling = 1.0

    def command_speed(self, qd_target, acceleration: float) -> None:
        lim = UR5_MAX_JOINT_SPEED
        self.qd_target = [max(-lim[i], min(lim[i], float(v))) if math.isfinite(v) else 0.0
                          for i, v in enumerate(qd_target)]
        self.acceleration = max(1e-3, float(acceleration)) if math.isfinite(acceleration) else 1.4

    def stop(self, deceleration: float) -> None:
        self.qd_target = [0.0] * 6
        self.acceleration = max(1e-3, float(deceleration))

    def halt(self) -> None:
        self.qd_target = [0.0] * 6
        self.qd = [0.0] * 6
        self.qdd = [0.0] * 6

    def step(self, dt: float, may_move: bool) -> None:
        if not may_move:
            self.qd_target = [0.0] * 6
            self.acceleration = max(self.acceleration, STOP_DECELERATION)
        s = self.speed_scaling
        dv_max = self.acceleration * dt * max(s, 1e-3) ** 2
        for i in range(6):
            target = self.qd_target[i] * s
            dv = max(-dv_max, min(dv_max, target - self.qd[i]))
            qd_new = self.qd[i] + dv
            q_new = self.q[i] + 0.5 * (self.qd[i] + qd_new) * dt
            if abs(q_new) > UR5_JOINT_LIMIT_RAD:  # a joint limit: stop that joint there
                q_new = math.copysign(UR5_JOINT_LIMIT_RAD, q_new)
                qd_new = 0.0
            self.qdd[i] = (qd_new - self.qd[i]) / dt
            self.qd[i] = qd_new
            self.q[i] = q_new
