"""Figures of one experiment run, like the paper's: safety functions, decay rates, obstacle velocity estimate,
tracking errors, joint velocities, the end-effector path and (with a baseline run) the altitude.

Everything is drawn with matplotlib's non-interactive Agg backend into PNG files; SI units, world frame W.
"""

from __future__ import annotations

import contextlib
import pathlib
from typing import Iterator

import numpy as np

from fasm.robot import DEFAULT_CRITICAL_POINTS, JOINT_NAMES
from fasm.metrics import RunResult, Trace

DPI = 120
WIDE = (9.0, 5.0)
TALL = (9.0, 7.0)
AXES = ("x", "y", "z")
QUAT_AXES = ("w", "x", "y", "z")
NO_OBSTACLE_NOTE = "no obstacle in this scenario"
MIN_VELOCITY_SPAN_M_S = 0.1  # the velocity panels span at least this much
MIN_GAMMA_SPAN = 0.05  # and the decay-rate panel at least this much
VIEW_MARGIN_M = 0.15  # the trajectory views show the obstacle's path only this close to the arm's region


def write_figures(result: RunResult, out_dir: pathlib.Path) -> list[pathlib.Path]:
    """Write the run's PNG figures into out_dir (created if missing) and return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits import mplot3d  # noqa: F401  (registers the "3d" projection)

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    drawers = [
        ("safety_H.png", WIDE, _draw_safety),
        ("decay_rates.png", WIDE, _draw_decay_rates),
        ("obstacle_velocity.png", TALL, _draw_obstacle_velocity),
        ("tracking_errors.png", TALL, _draw_tracking_errors),
        ("joint_velocities.png", WIDE, _draw_joint_velocities),
        ("trajectory.png", (13.0, 5.5), _draw_trajectory),
    ]
    if result.baseline is not None:
        drawers.append(("altitude.png", WIDE, _draw_altitude))
    written = []
    for name, size, draw in drawers:
        path = out_dir / name
        with _figure(plt, size) as fig:
            draw(fig, result)
            fig.suptitle(_title(result))
            fig.savefig(path, dpi=DPI)
        written.append(path)
    return written


@contextlib.contextmanager
def _figure(plt, size: tuple[float, float]) -> Iterator:
    """A pyplot figure that is closed however the drawing ends."""
    fig = plt.figure(figsize=size, layout="constrained")
    try:
        yield fig
    finally:
        plt.close(fig)


def _title(result: RunResult) -> str:
    c = result.metrics.get("controller") or {}
    sc = result.scenario.controller
    kind, horizon, p_gamma = c.get("kind", sc.kind), c.get("horizon", sc.horizon), c.get("p_gamma", sc.p_gamma)
    return f"{result.scenario.name}: {kind} controller, horizon N = {horizon}, $p_\\gamma$ = {p_gamma:g}"


def _point_names(n_points: int) -> list[str]:
    """Point 0 is the end effector, the others the critical points (named by their link when they are the defaults)."""
    if n_points - 1 == len(DEFAULT_CRITICAL_POINTS):
        return ["end effector"] + [f"CP{i + 1} ({p.frame})" for i, p in enumerate(DEFAULT_CRITICAL_POINTS)]
    return ["end effector"] + [f"CP{i}" for i in range(1, n_points)]


def _time_axis(ax, t_s: np.ndarray, label: bool = True) -> None:
    """Common x axis of the time plots: the run's span, a grid, and the label when asked."""
    ax.set_xlim(t_s[0], t_s[-1] if t_s[-1] > t_s[0] else t_s[0] + 1.0)
    ax.grid(alpha=0.3)
    if label:
        ax.set_xlabel("time t [s]")


def _note(ax, text: str = NO_OBSTACLE_NOTE) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=12, color="0.4")


def _closest_obstacle(trace: Trace) -> np.ndarray:
    """(K, P) index of the obstacle with the smallest controller H, per step and barrier point."""
    H = np.where(np.isnan(trace.H_m), np.inf, trace.H_m)
    return np.argmin(H, axis=1)


def _draw_safety(fig, result: RunResult) -> None:
    """H of every barrier point (min over obstacles) and the true h of the point that came closest."""
    tr = result.trace
    ax = fig.add_subplot()
    _time_axis(ax, tr.t_s)
    ax.set_ylabel("safety function H [m]")
    ax.axhline(0.0, color="k", ls="--", lw=1.0, label="H = 0")
    if tr.H_m.shape[1] == 0:
        ax.set_ylim(-0.1, 1.0)
        _note(ax)
        return
    H = tr.H_m.min(axis=1)
    H = np.where(np.isfinite(H), H, np.nan)  # +inf before the observer has an estimate
    names = _point_names(H.shape[1])
    for p, name in enumerate(names):
        ax.plot(tr.t_s, H[:, p], lw=2.0 if p == 0 else 1.2, label=f"H, {name}")
    h = tr.h_true_m.min(axis=1)
    closest = int(np.argmin(h.min(axis=0)))
    ax.plot(tr.t_s, h[:, closest], color="k", lw=0.7, label=f"true h, {names[closest]} (closest)")
    ax.legend(fontsize=8, ncol=2, loc="best")


def _draw_decay_rates(fig, result: RunResult) -> None:
    """Gamma of every barrier point, for the obstacle that is closest to it."""
    tr = result.trace
    ax = fig.add_subplot()
    _time_axis(ax, tr.t_s)
    ax.set_ylabel(r"decay rate $\gamma$ [-]")
    if tr.gamma.shape[1] == 0:
        _note(ax)
        return
    gamma = np.take_along_axis(tr.gamma, _closest_obstacle(tr)[:, None, :], axis=1)[:, 0, :]
    for p, name in enumerate(_point_names(gamma.shape[1])):
        ax.plot(tr.t_s, gamma[:, p], lw=2.0 if p == 0 else 1.2, label=rf"$\gamma$, {name}")
    if np.isfinite(gamma).any():
        ax.legend(fontsize=8, ncol=2, loc="best")
        _min_span(ax, MIN_GAMMA_SPAN)
    else:
        _note(ax, r"no $\gamma$ estimate in this run")


def _draw_obstacle_velocity(fig, result: RunResult) -> None:
    """Estimated obstacle velocity per axis against the finite difference of the true centres."""
    tr = result.trace
    axes = fig.subplots(3, 1, sharex=True)
    n_obstacles = tr.obstacle_W.shape[1]
    true_vel = np.gradient(tr.obstacle_W, tr.t_s, axis=0) if n_obstacles and len(tr.t_s) > 1 else np.zeros_like(tr.obstacle_W)
    for i, ax in enumerate(axes):
        _time_axis(ax, tr.t_s, label=i == 2)
        ax.set_ylabel(f"$v_{AXES[i]}$ [m/s] (W)")
        for m in range(n_obstacles):
            line, = ax.plot(tr.t_s, tr.obstacle_vel_est[:, m, i], lw=2.5, alpha=0.6, label=f"obstacle {m}: estimate")
            ax.plot(tr.t_s, true_vel[:, m, i], ls="--", lw=1.0, color=line.get_color(), label=f"obstacle {m}: true")
        if n_obstacles:
            _min_span(ax, MIN_VELOCITY_SPAN_M_S)
        else:
            _note(ax)
    if n_obstacles:
        axes[0].legend(fontsize=8, loc="best")


def _min_span(ax, span: float) -> None:
    """Widen the y range to at least span and print plain tick labels, so that round-off does not fill a panel."""
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = (lo + hi) / 2.0
        ax.set_ylim(mid - span / 2.0, mid + span / 2.0)


def _draw_tracking_errors(fig, result: RunResult) -> None:
    """Position and quaternion error components of the end effector against the reference."""
    tr = result.trace
    quat = tr.ee_quat_wxyz * np.where(np.sum(tr.ee_quat_wxyz * tr.ref_quat_wxyz, axis=1) < 0, -1.0, 1.0)[:, None]
    pos_ax, quat_ax = fig.subplots(2, 1, sharex=True)
    for i, name in enumerate(AXES):
        pos_ax.plot(tr.t_s, tr.ee_pos_W[:, i] - tr.ref_pos_W[:, i], label=f"$e_{name}$")
    for i, name in enumerate(QUAT_AXES):
        quat_ax.plot(tr.t_s, quat[:, i] - tr.ref_quat_wxyz[:, i], label=f"$e_{{q,{name}}}$")
    pos_ax.set_ylabel("position error $p - p_{ref}$ [m] (W)")
    quat_ax.set_ylabel("quaternion error $q - q_{ref}$ [-]")
    for ax in (pos_ax, quat_ax):
        _time_axis(ax, tr.t_s, label=ax is quat_ax)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.legend(fontsize=8, loc="best")


def _spans(t_s: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Time intervals [start, end) of the runs of True in mask, a step lasting until the next sample."""
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.0
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return [(float(t_s[a]), float(t_s[b - 1]) + dt) for a, b in zip(starts, ends)]


def _draw_joint_velocities(fig, result: RunResult) -> None:
    """The six commanded joint velocities with the limits, braking steps shaded."""
    tr = result.trace
    u_max = result.scenario.controller.u_max_rad_s
    ax = fig.add_subplot()
    for j in range(tr.u_rad_s.shape[1]):
        ax.plot(tr.t_s, tr.u_rad_s[:, j], lw=1.2, label=JOINT_NAMES[j] if j < len(JOINT_NAMES) else f"joint {j}")
    for sign in (1.0, -1.0):
        ax.axhline(sign * u_max, color="k", ls="--", lw=1.0, label=rf"$\pm u_{{max}}$ = {u_max:g} rad/s" if sign > 0 else None)
    for n, (a, b) in enumerate(_spans(tr.t_s, tr.braking)):
        ax.axvspan(a, b, color="tab:red", alpha=0.15, lw=0, label="braking (QP infeasible)" if n == 0 else None)
    _time_axis(ax, tr.t_s)
    ax.set_ylabel("commanded joint velocity u [rad/s]")
    ax.set_ylim(-1.25 * u_max, 1.25 * u_max)
    ax.legend(fontsize=8, ncol=2, loc="best")


def _targets(trace: Trace) -> np.ndarray:
    """The distinct reference positions, in the order they are first used."""
    _, first = np.unique(trace.ref_pos_W, axis=0, return_index=True)
    return trace.ref_pos_W[np.sort(first)]


def _closest_approach(trace: Trace, m: int) -> int:
    """The step at which some barrier point is closest to obstacle m."""
    return int(np.argmin(trace.h_true_m[:, m, :].min(axis=1)))


def _draw_trajectory(fig, result: RunResult) -> None:
    """End-effector path in 3-D and in a y-z side view, with the obstacles' paths and their spheres at closest approach."""
    tr = result.trace
    radii = [o.radius_m for o in result.scenario.obstacles]
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    side = fig.add_subplot(1, 2, 2)
    ee, targets = tr.ee_pos_W, _targets(tr)
    approach = [_closest_approach(tr, m) for m in range(tr.obstacle_W.shape[1])]
    centres = np.array([tr.obstacle_W[k, m] for m, k in enumerate(approach)]).reshape(-1, 3)
    region = np.vstack([ee, targets, *[c + s * r for c, r in zip(centres, radii) for s in (-1.0, 1.0)]])
    lo, hi = region.min(axis=0) - VIEW_MARGIN_M, region.max(axis=0) + VIEW_MARGIN_M

    ax3.plot(*ee.T, color="tab:blue", lw=2.0, label="end effector")
    side.plot(ee[:, 1], ee[:, 2], color="tab:blue", lw=2.0, label="end effector")
    ax3.scatter(*ee[0], color="tab:green", marker="o", s=40, label="start")
    side.scatter(ee[0, 1], ee[0, 2], color="tab:green", marker="o", s=40, label="start", zorder=3)
    ax3.scatter(*targets.T, color="tab:red", marker="*", s=90, label="target")
    side.scatter(targets[:, 1], targets[:, 2], color="tab:red", marker="*", s=90, label="target", zorder=3)
    for m, (k, centre, radius) in enumerate(zip(approach, centres, radii)):
        path = tr.obstacle_W[:, m].copy()
        path[np.any((path < lo) | (path > hi), axis=1)] = np.nan  # only the part near the arm
        label = f"obstacle {m} at closest approach, t = {tr.t_s[k]:.2f} s"
        ax3.plot(*path.T, color="tab:orange", ls="--", lw=1.0)
        side.plot(path[:, 1], path[:, 2], color="tab:orange", ls="--", lw=1.0, label=f"obstacle {m} path")
        _sphere(ax3, centre, radius, label)
        side.add_patch(_circle(centre[1:], radius, label))
        ax3.scatter(*ee[k], color="tab:purple", marker="x", s=40)
        side.scatter(ee[k, 1], ee[k, 2], color="tab:purple", marker="x", s=40, zorder=3,
                     label="end effector at closest approach" if m == 0 else None)
    centre, half = (lo + hi) / 2.0, float((hi - lo).max()) / 2.0
    ax3.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
            zlim=(centre[2] - half, centre[2] + half), xlabel="x [m] (W)", ylabel="y [m] (W)", zlabel="z [m] (W)")
    ax3.set_box_aspect((1.0, 1.0, 1.0))
    ax3.legend(fontsize=8, loc="upper left")
    side.set(xlabel="y [m] (W)", ylabel="z [m] (W)", title="side view (y-z)" + ("" if radii else f", {NO_OBSTACLE_NOTE}"))
    side.set_aspect("equal", adjustable="datalim")
    side.legend(fontsize=8, loc="best")
    side.grid(alpha=0.3)


def _sphere(ax, centre: np.ndarray, radius: float, label: str) -> None:
    u, v = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, 25), np.linspace(0.0, np.pi, 13))
    ax.plot_wireframe(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                      centre[2] + radius * np.cos(v), color="tab:orange", lw=0.5, alpha=0.6, label=label)


def _circle(centre_yz: np.ndarray, radius: float, label: str):
    from matplotlib.patches import Circle

    return Circle(tuple(centre_yz), radius, fill=True, facecolor="tab:orange", edgecolor="tab:orange", alpha=0.3, label=label)


def _draw_altitude(fig, result: RunResult) -> None:
    """End-effector altitude with and without the obstacle, and the trigger moment."""
    tr, base = result.trace, result.baseline
    assert base is not None, "the altitude figure needs the obstacle-free baseline run"
    ax = fig.add_subplot()
    ax.plot(tr.t_s, tr.ee_pos_W[:, 2], lw=2.0, label="with obstacle")
    ax.plot(base.t_s, base.ee_pos_W[:, 2], ls="--", lw=1.5, label="without obstacle (baseline)")
    trigger = result.metrics.get("trigger_time_s")
    if trigger is not None:
        ax.axvline(trigger, color="tab:red", ls=":", lw=1.5, label=f"trigger, t = {trigger:.2f} s")
    _time_axis(ax, tr.t_s)
    ax.set_ylabel("end-effector altitude z [m] (W)")
    ax.legend(fontsize=9, loc="best")
