"""The controller's configuration: its parameters and its solver's settings, SI units.

The types live below the services so that a scenario or a cell file can be read and checked without loading the
controller (numba, ProxSuite); the controller (`fasm.controller`) builds its QP from them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from fasm.errors import ConfigError

CONTROLLER_KINDS = ("fasm", "mpc-dc", "cbf-fixed")
FALLBACKS = ("brake", "least-violation", "soft-barriers")
ROBOT_MODELS = ("points", "body")  # what the barriers keep clear (fasm.body); the first is the paper's
QP_SOLVERS = ("daqp", "proxqp")  # the QP backends (fasm.controller.qp.make_solver); the first is the default
N_JOINTS = 6


@dataclass(frozen=True)
class SolverSettings:
    """The QP backends' settings: DAQP's (daqp_*) and ProxQP's (the rest). ProxQP's tolerances: 1e-5 (10 um, 1e-5 rad/s) halves the worst solve times against 1e-6 at N = 10 (see
    docs/BENCHMARKS.md); a solution is used only if no row is broken by more than `feasibility_tol`."""

    eps_abs: float = 1e-5
    eps_rel: float = 0.0
    # Outer (proximal) iterations (ProxQP's info.iter_ext). ProxQP does not detect our
    # infeasible QPs: they run to the cap, 4-10 inner iterations an outer one, 20-130 ms at N = 5 with three
    # obstacles at 50 outer; the solved ones took at most 16 outer.
    max_iter: int = 20
    max_iter_in: int = 20  # inner iterations per outer one; ProxQP's default, 1500, let a hopeless QP run for seconds
    feasibility_tol: float = 1e-4
    # Also stop on the duality gap (to eps_abs, in the units of the objective ProxQP sees). ProxQP's residuals do not
    # test complementarity: a warm start keeps the previous multipliers, its augmented Lagrangian counts a row as
    # active while its slack is under |z| mu_in, and without the check solves stopped "solved" at points that were
    # not the minimiser (docs/BENCHMARKS.md, "The minimiser, not a point near it"; tests/test_qp.py). The
    # normalisation below keeps the multipliers small, so the check costs few outer iterations. The least-violation
    # (ProxQP only.)
    check_duality_gap: bool = True
    # A solve that took more inner iterations in all than this (ProxQP's info.iter, the count QPSolution reports)
    # starts the next one with ProxQP's proximal parameters reset (COLD_START_WITH_PREVIOUS_RESULT) instead of a
    # plain warm start, which also keeps the previous mu: once hard steps have driven mu_in to its floor (1e-8),
    # every later solve of a changed active set took 100-400 inner iterations, steps of 50-300 ms with two or three
    # obstacles at N = 5 (docs/BENCHMARKS.md, "Several obstacles"). Always resetting costs the easy steps: near the
    # goal it stops the tracking short (tests/test_paper.py). 10, not 20: the arm's first
    # seconds at N = 10 alternate long warm solves at the floor with resets, and 10 cuts their iterations' p99 from
    # 22-24 to 18 (docs/BENCHMARKS.md, "The reset threshold and the rows the box implies").
    reset_after_inner_iterations: int = 10
    # The penalty mu_in every reset starts from (ProxQP's default_mu_in; the first solve after init keeps ProxQP's
    # 0.1): 1e-3, not 0.1. From 0.1 a hard step spent most of its outer iterations driving mu_in back down to
    # 1e-7..1e-8, and at N = 10 the paper's runs hit the outer cap once in their first second (a braking step with
    # the obstacle 25 cm away). 1e-4 made the three-obstacle runs slower (docs/BENCHMARKS.md, "The penalty a reset
    # starts from"). The least-violation fallback's solver takes the same value.
    reset_mu_in: float = 1e-3
    # ProxQP is given the objective divided by the smallest diagonal entry of H when that is above 1 (the minimiser
    # is the same): 2 R + ... ~ 100 in the paper's MPC, whose cost gradient is O(1e2..1e4) (Q = 2000 on metres,
    # P_gamma = 1000) and whose multipliers, unscaled, reach ~1e3, which the duality-gap check then needs many outer
    # iterations to clear. Never scaled up: a tiny diagonal entry must not blow the objective up.
    normalise_objective: bool = True
    # ProxQP is given +-inf for every row bound that the box alone implies (the bound holds at every point of the
    # box): the joint-box rows of a joint far from its limits, barrier rows of points the commands hardly move.
    # The minimiser is the same; ProxQP's line search and products skip the rows. In a replay of exp1-large-fast's
    # QPs at N = 10: 70 of 130 rows, 12 % off each iteration, the same iterates.
    # The rows stay in the QP the caller keeps, against which the solution is checked.
    drop_rows_implied_by_the_box: bool = True
    # DAQP's cap on its active-set iterations (each adds or drops one row of the working set): the step's
    # deterministic budget. The hardest corpus steps take under 100 from a cold start; the cap stops a cycling solve.
    daqp_iter_limit: int = 1000
    # DAQP's primal feasibility tolerance [m, rad]: its default, well inside feasibility_tol.
    daqp_primal_tol: float = 1e-6


@dataclass(frozen=True)
class MPCConfig:
    """Controller parameters, SI units. Defaults are the paper's (section "Experimental Studies")."""

    kind: str = "fasm"  # the paper's controller; "mpc-dc": H >= 0 on the predicted states; "cbf-fixed": one fixed gamma
    horizon: int = 1  # N: the number of inputs u_0..u_{N-1} the QP plans
    ts_s: float = 0.04  # the prediction step, and by default the control period
    Q: float = 2000.0  # the weight of the end effector's position error [per m^2] in the cost
    R: float = 50.0  # the weight of the joint velocities [per (rad/s)^2] in the cost
    p_gamma: float = 1000.0  # P_gamma: the cost P ||gamma||^2 of the end effector's decay rates
    p_j: float | None = None  # P_j: that of the critical points' decay rates; not set: p_gamma (the paper gives none)
    gamma_min: float = 1e-6  # the paper's open bound 0 < gamma
    gamma_fixed: float = 0.2  # the decay rate of the fixed-gamma CBF MPC
    u_max_rad_s: float = 0.6  # |u| <= this for every joint (a cell's [limits] max_speed_rad_s sets it)
    joint_min_rad: tuple[float, ...] = (-2.5, -2.5, -2.5, -2.5, -2.0, -2.0)  # the joint box's lower corner, 6 joints
    joint_max_rad: tuple[float, ...] = (2.5, 2.5, 2.5, 2.5, 2.0, 0.0)  # the joint box's upper corner
    accel_limit_rad_s2: float | None = None  # the cap on the change of u between steps / ts_s; not set: none
    # Take the acceleration limit from the scenario's plant (Scenario.controller_settings): the QP then plans only the
    # motion the joints can follow, so its barrier rows do not count on a recovery the plant's acceleration cap
    # withholds; a plant without a cap gives none. Exclusive with accel_limit_rad_s2.
    accel_limit_from_plant: bool = False
    d_min_m: float = 0.001  # the smallest distance the barrier divides by (a point at an obstacle's centre)
    max_obstacles: int = 1  # the QP's obstacle slots, set from the cell's obstacle_slots
    # How long [s] of plant time the controller trusts an obstacle estimate (either side of the joint state's time):
    # an older one brakes the arm. A cell's track_timeout_s must exceed it, so that a sensor that stops is braked on
    # before its track ends.
    estimate_max_age_s: float = 0.25
    # Beyond the paper (docs/SAFETY.md, "Safety options"); the defaults are the paper's controller.

    # What a step does when its QP has no solution: "brake" (the paper's safe action); "least-violation": solve a
    # second QP, the same rows with slacks on the barrier rows (one for the spheres', a cheaper one for the obstacles'
    # paths'), and apply the smallest motion that breaks the CBFSC least (it moves away from an obstacle that a stop
    # would let in), flagged as braking in the diagnostics (fallbacks.LeastViolation); "soft-barriers": the same
    # slacks priced in the step's one QP (an exact penalty; fallbacks.SoftBarriers), one solve a step.
    fallback: str = "brake"
    # A floor on the decay rate of a (point, obstacle) pair already inside the margin (H < 0): None relaxes it to
    # gamma_min as the paper's bounds allow; a floor g demands H_{k+1} >= (1 - g) H_k, a recovery of g |H| a step.
    # With obstacle_lookahead_s, H is the distance to the obstacle's path: a point in the path's margin must leave it.
    gamma_floor_inside: float | None = None
    # Hold still (brake) while fewer obstacles have an estimate than are expected: every slot in the closed loop, the
    # obstacles the perception has reported in the controller service (capped at its slots).
    wait_for_obstacles: bool = False
    # How long [s] the plant may keep a joint moving after a command (actuation delay, tracking lag, braking at its
    # acceleration cap). The joint-box rows then bound where the joint comes to rest, theta_{i+1} + stop_s u_i,
    # instead of theta_{i+1}: a plant that lags its command cannot carry the joint past the box. 0: the paper's rows.
    joint_stop_s: float = 0.0
    # How far ahead [s] an obstacle's path is kept clear: the barrier of a point is its distance to the segment the
    # obstacle's predicted centre covers in this time at its estimated velocity, [o_i, o_i + T v], instead of to the
    # centre o_i alone (H, the decay-rate floor and the diagnostics with it), so that a point in the obstacle's way
    # moves out of its path rather than back along it, into a corner of the joint box (docs/SAFETY.md). A point
    # already inside the sphere's margin keeps the sphere as its barrier: it gets away from the obstacle first.
    # 0: the paper's barrier.
    obstacle_lookahead_s: float = 0.0
    # The QP backend: "daqp" (a dual active-set solver, the default by measurement: docs/BENCHMARKS.md, "QP solvers
    # on the hard steps") or "proxqp" (ProxSuite's dense ProxQP).
    qp_solver: str = "daqp"
    # The time a step's solve may take [ms]. A solve stopped at it (or at SolverSettings.daqp_iter_limit) applies the
    # previous plan's next command if that still keeps every row of this step's QP, else the braking command, and is
    # flagged (StepDiagnostics.over_budget). Half the paper's 40 ms period: the rest is the step's kinematics,
    # assembly and messages. None: no time budget (ProxQP has none of its own; its iteration caps bound it).
    solve_budget_ms: float | None = 20.0
    # What the barriers keep clear: "points", the paper's end-effector origin and one point on each link; "body",
    # every moving link's capsule (fasm.body: fitted to the URDF's collision meshes, each vertex inside) and the tool's,
    # one barrier per capsule and obstacle, its decay rate gamma_e the end effector's capsule's.
    robot_model: str = "points"
    # A tool or gripper at the flange (tool0): a capsule from the flange along tool0's z, of this length and radius
    # [m]; 0 length and 0 radius: no tool (the body model's end element is then the wrist_3 link).
    tool_length_m: float = 0.0
    tool_radius_m: float = 0.0  # the tool capsule's radius (see tool_length_m)
    solver: SolverSettings = field(default_factory=SolverSettings)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("kind", "solver", "fallback", "qp_solver", "robot_model", "wait_for_obstacles", "accel_limit_from_plant") or value is None:
                continue
            values = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
                raise ConfigError(f"{f.name}={value!r}: expected {'numbers' if isinstance(value, tuple) else 'a number'}")
        if self.kind not in CONTROLLER_KINDS:
            raise ConfigError(f"controller kind {self.kind!r} is unknown; choose one of {', '.join(CONTROLLER_KINDS)}")
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 50):
            raise ConfigError(f"horizon={self.horizon!r}: expected a whole number of steps from 1 to 50")
        positive = {"ts_s": self.ts_s, "Q": self.Q, "R": self.R, "p_gamma": self.p_gamma, "u_max_rad_s": self.u_max_rad_s,
                    "estimate_max_age_s": self.estimate_max_age_s}
        if self.p_j is not None:
            positive["p_j"] = self.p_j
        if self.accel_limit_rad_s2 is not None:
            positive["accel_limit_rad_s2"] = self.accel_limit_rad_s2
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name}={value!r}: expected a positive finite number")
        if not 0 < self.gamma_min <= 1:
            raise ConfigError(f"gamma_min={self.gamma_min!r}: expected 0 < gamma_min <= 1")
        if not 0 < self.gamma_fixed <= 1:
            raise ConfigError(f"gamma_fixed={self.gamma_fixed!r}: expected 0 < gamma_fixed <= 1")
        if self.qp_solver not in QP_SOLVERS:
            raise ConfigError(f"qp_solver={self.qp_solver!r}: choose one of {', '.join(QP_SOLVERS)}")
        if self.solve_budget_ms is not None and not (np.isfinite(self.solve_budget_ms) and self.solve_budget_ms > 0):
            raise ConfigError(f"solve_budget_ms={self.solve_budget_ms!r}: expected a positive time in ms, or none")
        if self.robot_model not in ROBOT_MODELS:
            raise ConfigError(f"robot_model={self.robot_model!r}: choose one of {', '.join(ROBOT_MODELS)} (the paper's "
                              "seven barrier points, or the link capsules of the whole arm)")
        if not (np.isfinite(self.tool_length_m) and self.tool_length_m >= 0
                and np.isfinite(self.tool_radius_m) and self.tool_radius_m >= 0):
            raise ConfigError(f"tool_length_m={self.tool_length_m!r}, tool_radius_m={self.tool_radius_m!r}: expected "
                              "lengths of 0 m or more (0 and 0: no tool)")
        if self.fallback not in FALLBACKS:
            raise ConfigError(f"fallback={self.fallback!r}: choose one of {', '.join(FALLBACKS)}")
        if self.gamma_floor_inside is not None and not 0 < self.gamma_floor_inside <= 1:
            raise ConfigError(f"gamma_floor_inside={self.gamma_floor_inside!r}: expected 0 < floor <= 1, or none")
        if not isinstance(self.wait_for_obstacles, bool):
            raise ConfigError(f"wait_for_obstacles={self.wait_for_obstacles!r}: expected true or false")
        if not isinstance(self.accel_limit_from_plant, bool):
            raise ConfigError(f"accel_limit_from_plant={self.accel_limit_from_plant!r}: expected true or false")
        if self.accel_limit_from_plant and self.accel_limit_rad_s2 is not None:
            raise ConfigError(f"accel_limit_from_plant = true and accel_limit_rad_s2 = {self.accel_limit_rad_s2}: set "
                              "one of them (the plant's limit, or a limit of the controller's own)")
        if not (np.isfinite(self.joint_stop_s) and self.joint_stop_s >= 0):
            raise ConfigError(f"joint_stop_s={self.joint_stop_s!r}: expected a time of 0 s or more")
        if not (np.isfinite(self.obstacle_lookahead_s) and self.obstacle_lookahead_s >= 0):
            raise ConfigError(f"obstacle_lookahead_s={self.obstacle_lookahead_s!r}: expected a time of 0 s or more")
        if not self.d_min_m >= 0:
            raise ConfigError(f"d_min_m={self.d_min_m!r}: expected a distance >= 0 m")
        if len(self.joint_min_rad) != N_JOINTS or len(self.joint_max_rad) != N_JOINTS:
            raise ConfigError(f"joint_min_rad and joint_max_rad need {N_JOINTS} values each")
        if any(lo >= hi for lo, hi in zip(self.joint_min_rad, self.joint_max_rad)):
            raise ConfigError(f"joint box {self.joint_min_rad} .. {self.joint_max_rad}: every minimum must be below its maximum")
        if not (isinstance(self.max_obstacles, int) and self.max_obstacles >= 0):
            raise ConfigError(f"max_obstacles={self.max_obstacles!r}: expected a whole number >= 0")

    @property
    def p_j_effective(self) -> float:
        return self.p_gamma if self.p_j is None else self.p_j
