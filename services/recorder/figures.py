"""Figures of one experiment run, like the paper's: safety functions, decay rates, obstacle velocity estimate,
tracking errors, joint velocities, the end-effector path and the altitude (against the obstacle-free run's when
there is one).

A figure's data comes from a pure function of the run (`safety_series`, `tracking_series`, `altitude_series`: the
plotted arrays and axis limits), so tests compare what is drawn with the metrics; the drawers only draw it. Drawn
with matplotlib's non-interactive Agg backend into PNG files; SI units unless an axis says cm, world frame W.
Each drawer places its axes with fixed margins in inches (`lay_out`), chosen for its labels, not with a layout engine:
matplotlib's constrained layout measures every artist before drawing, which would cost more than the drawing.
"""

from __future__ import annotations

import contextlib
import pathlib
import textwrap
from dataclasses import dataclass
from typing import Callable, Iterator, NamedTuple

import numpy as np

from fasm.robot import DEFAULT_CRITICAL_POINTS, JOINT_NAMES
from fasm.metrics import RunResult, Trace
from fasm.rotations import rotation_angle_between

DPI = 120
WIDE = (9.0, 5.0)
TALL = (9.0, 7.0)
AXES = ("x", "y", "z")
NO_OBSTACLE_NOTE = "no obstacle in this scenario"
MIN_VELOCITY_SPAN_M_S = 0.1  # the velocity panels span at least this much
MIN_GAMMA_SPAN = 0.05  # and the decay-rate panel at least this much
VIEW_MARGIN_M = 0.15  # the trajectory views show the obstacle's path only this close to the arm's region
ZOOM_RISE_CM = 20.0  # the encounter: the steps around the closest approach where h is within this of its minimum
ZOOM_PAD_S = 1.0  # and this long before and after
CM = 100.0  # [cm/m]


class Margins(NamedTuple):
    """A figure's fixed layout [in]: the space between the axes' frames and the figure's edges, and between axes.
    Wide enough for the tick labels, axis labels, titles and suptitle each figure has."""

    left_in: float = 0.85  # tick labels of up to about seven characters and the y label
    right_in: float = 0.15  # the last x tick label's overhang
    bottom_in: float = 0.5  # x tick labels and the x label
    top_in: float = 0.42  # the suptitle, and half the top tick label below it
    hgap_in: float = 0.0  # between rows of axes
    wgap_in: float = 0.0  # between columns of axes


def lay_out(fig, margins: Margins) -> None:
    """Place the figure's subplot grid with the given margins, whatever the figure's size and grid shape."""
    width_in, height_in = fig.get_size_inches()
    grids = [ax.get_subplotspec().get_gridspec().get_geometry() for ax in fig.axes if ax.get_subplotspec() is not None]
    rows, cols = max([r for r, _ in grids], default=1), max([c for _, c in grids], default=1)
    axes_h = (height_in - margins.top_in - margins.bottom_in - (rows - 1) * margins.hgap_in) / rows
    axes_w = (width_in - margins.left_in - margins.right_in - (cols - 1) * margins.wgap_in) / cols
    fig.subplots_adjust(left=margins.left_in / width_in, right=1.0 - margins.right_in / width_in,
                        bottom=margins.bottom_in / height_in, top=1.0 - margins.top_in / height_in,
                        hspace=margins.hgap_in / axes_h, wspace=margins.wgap_in / axes_w)


@dataclass(frozen=True)
class FigureSpec:
    """One figure of a run: its file name, its size [in] and the drawer that fills and lays out the figure."""

    name: str
    size_in: tuple[float, float]
    draw: Callable[..., None]  # draw(figure, result)


def write_figures(result: RunResult, out_dir: pathlib.Path) -> list[pathlib.Path]:
    """Write the run's PNG figures into out_dir (created if missing) and return their paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for spec in FIGURES:
        path = out_dir / spec.name
        with drawn(spec, result) as fig:
            fig.savefig(path, dpi=DPI)
        written.append(path)
    return written


@contextlib.contextmanager
def drawn(spec: FigureSpec, result: RunResult) -> Iterator:
    """The run's figure of spec, drawn, laid out and titled (on the Agg backend), closed however its use ends."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits import mplot3d  # noqa: F401  (registers the "3d" projection)

    fig = plt.figure(figsize=spec.size_in, dpi=DPI)
    try:
        spec.draw(fig, result)
        fig.suptitle(_title(result))
        yield fig
    finally:
        plt.close(fig)


def _title(result: RunResult) -> str:
    c = result.metrics.get("controller") or {}
    sc = result.scenario.cell.controller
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


@dataclass(frozen=True)
class SafetySeries:
    """What safety_H.png draws [cm]: at each control step the true h and the controller's H, each the minimum over
    the barrier points and obstacles, the run's minima and the encounter (the window the lower panel zooms on)."""

    t_s: np.ndarray  # (K,) [s]
    h_cm: np.ndarray  # (K,) true h = ||x - o|| - R_o - d_min
    H_cm: np.ndarray  # (K,) the controller's H (from the GPIO's estimate, less r_d); NaN before an estimate
    r_d_cm: float  # the observer margin: h = r_d is H = 0
    min_h_cm: float  # the metrics' min h, over every plant step (so at most min(h_cm))
    min_H_cm: float  # the metrics' min H = min h - r_d
    t_min_s: float  # the control step where h_cm is smallest
    closest: str  # the barrier point that came closest
    window_s: tuple[float, float]  # the zoom's time range [s]
    ylim_cm: tuple[float, float]  # the zoom's h range [cm]


def encounter_window(t_s: np.ndarray, h: np.ndarray, k: int, rise: float, pad_s: float) -> tuple[float, float]:
    """The time range [s] of the steps around step k where h stays within `rise` of h[k], padded by pad_s."""
    outside = np.nonzero(h > h[k] + rise)[0]
    before, after = outside[outside < k], outside[outside > k]
    a = int(before.max()) + 1 if len(before) else 0
    b = int(after.min()) - 1 if len(after) else len(t_s) - 1
    return max(float(t_s[0]), float(t_s[a]) - pad_s), min(float(t_s[-1]), float(t_s[b]) + pad_s)


def safety_series(result: RunResult) -> SafetySeries | None:
    """The safety figure's data, or None for a run without obstacles."""
    tr, m = result.trace, result.metrics
    if tr.h_true_m.shape[1] == 0 or m.get("min_h_m") is None:
        return None
    h_points = tr.h_true_m.min(axis=1)  # (K, P)
    h_cm = h_points.min(axis=1) * CM
    H = tr.H_m.min(axis=(1, 2))
    H_cm = np.where(np.isfinite(H), H * CM, np.nan)
    k = int(np.argmin(h_cm))
    min_h_cm, min_H_cm = m["min_h_m"] * CM, m["min_H_m"] * CM
    window = encounter_window(tr.t_s, h_cm, k, ZOOM_RISE_CM, ZOOM_PAD_S)
    inside = (tr.t_s >= window[0]) & (tr.t_s <= window[1])
    H_inside = H_cm[inside & np.isfinite(H_cm)]
    lo = min(min_H_cm, 0.0, float(H_inside.min()) if len(H_inside) else 0.0)
    hi = max(min_h_cm + ZOOM_RISE_CM, min_h_cm - min_H_cm)
    pad = 0.08 * (hi - lo)
    return SafetySeries(tr.t_s, h_cm, H_cm, min_h_cm - min_H_cm, min_h_cm, min_H_cm, float(tr.t_s[k]),
                        _point_names(h_points.shape[1])[int(np.argmin(h_points[k]))], window, (lo - pad, hi + pad))


def _draw_safety(fig, result: RunResult) -> None:
    """The whole run's h above (the encounter shaded), the encounter below in cm: h, H, min h, min H and r_d."""
    s = safety_series(result)
    if s is None:
        ax = fig.add_subplot()
        _time_axis(ax, result.trace.t_s)
        ax.set_ylim(-0.1, 1.0)
        ax.set_ylabel("safety distance h [m]")
        _note(ax)
        lay_out(fig, Margins())
        return
    whole, zoom = fig.subplots(2, 1, height_ratios=(1.0, 2.4))
    whole.plot(s.t_s, s.h_cm / CM, color="k", lw=1.2)
    whole.axhline(0.0, color="tab:red", lw=0.8)
    whole.axvspan(*s.window_s, color="tab:blue", alpha=0.12, lw=0, label="the encounter (below)")
    _time_axis(whole, s.t_s)
    whole.set_ylabel("h [m], whole run")
    whole.legend(fontsize=8, loc="best")
    zoom.axhspan(s.ylim_cm[0], 0.0, color="0.5", alpha=0.15, lw=0, label="h < 0: collision")
    zoom.axhline(0.0, color="tab:red", lw=1.0, label="h = 0: the obstacle's surface + $d_{min}$")
    zoom.axhline(s.r_d_cm, color="tab:green", ls="--", lw=1.0, label=f"h = $r_d$ = {s.r_d_cm:.2f} cm: H = 0")
    zoom.plot(s.t_s, s.h_cm, color="k", lw=2.0, label="true h, closest point")
    zoom.plot(s.t_s, s.H_cm, color="tab:blue", lw=1.2, label="controller's H (GPIO estimate, less $r_d$)")
    zoom.scatter([s.t_min_s], [s.min_h_cm], color="k", marker="v", s=50, zorder=4,
                 label=f"min h = {s.min_h_cm:.2f} cm ({s.closest}, t = {s.t_min_s:.2f} s)")
    zoom.scatter([s.t_min_s], [s.min_H_cm], color="tab:blue", marker="v", s=50, zorder=4,
                 label=f"min H = min h - $r_d$ = {s.min_H_cm:.2f} cm")
    for n, (a, b) in enumerate(_spans(s.t_s, result.trace.braking)):
        zoom.axvspan(a, b, color="tab:red", alpha=0.15, lw=0, label="braking (QP infeasible)" if n == 0 else None)
    zoom.grid(alpha=0.3)
    zoom.set(xlim=s.window_s, ylim=s.ylim_cm, xlabel="time t [s]", ylabel="h, H [cm] (the encounter)")
    zoom.legend(fontsize=8, loc="best")
    lay_out(fig, Margins(hgap_in=0.6))


def _draw_decay_rates(fig, result: RunResult) -> None:
    """Gamma of every barrier point, for the obstacle that is closest to it."""
    tr = result.trace
    ax = fig.add_subplot()
    _time_axis(ax, tr.t_s)
    ax.set_ylabel(r"decay rate $\gamma$ [-]")
    lay_out(fig, Margins())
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
    lay_out(fig, Margins(hgap_in=0.2))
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


@dataclass(frozen=True)
class TrackingSeries:
    """What tracking_errors.png draws: the end effector's position error and its orientation error as an angle."""

    t_s: np.ndarray  # (K,) [s]
    position_error_m: np.ndarray  # (K, 3) p - p_ref [m] (W)
    position_error_norm_m: np.ndarray  # (K,) ||p - p_ref|| [m]
    orientation_error_rad: np.ndarray  # (K,) angle of the rotation from the reference to the end effector [rad]


def tracking_series(result: RunResult) -> TrackingSeries:
    """The tracking figure's data; its last values are the metrics' final errors."""
    tr = result.trace
    error = tr.ee_pos_W - tr.ref_pos_W
    angle = np.array([rotation_angle_between(q, r) for q, r in zip(tr.ee_quat_wxyz, tr.ref_quat_wxyz)])
    return TrackingSeries(tr.t_s, error, np.linalg.norm(error, axis=1), angle)


def _draw_tracking_errors(fig, result: RunResult) -> None:
    """Position error components and norm, and the orientation error angle, with their final values."""
    s = tracking_series(result)
    pos_ax, rot_ax = fig.subplots(2, 1, sharex=True)
    lay_out(fig, Margins(hgap_in=0.2))
    for i, name in enumerate(AXES):
        pos_ax.plot(s.t_s, s.position_error_m[:, i], lw=1.2, label=f"$e_{name}$")
    pos_ax.plot(s.t_s, s.position_error_norm_m, color="k", lw=1.8,
                label=f"$\\|e\\|$, final {s.position_error_norm_m[-1] * 1e3:.2f} mm")
    rot_ax.plot(s.t_s, s.orientation_error_rad, color="tab:purple", lw=1.8,
                label=f"angle, final {s.orientation_error_rad[-1]:.4f} rad")
    pos_ax.set_ylabel("position error $p - p_{ref}$ [m] (W)")
    rot_ax.set_ylabel("orientation error [rad]")
    rot_ax.set_ylim(bottom=0.0)
    for ax in (pos_ax, rot_ax):
        _time_axis(ax, s.t_s, label=ax is rot_ax)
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
    u_max = result.scenario.cell.controller.u_max_rad_s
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
    lay_out(fig, Margins())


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
    lay_out(fig, Margins(left_in=0.05, top_in=0.6, wgap_in=0.8))  # the 3-D axes keep their labels inside their box


def _sphere(ax, centre: np.ndarray, radius: float, label: str) -> None:
    u, v = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, 25), np.linspace(0.0, np.pi, 13))
    ax.plot_wireframe(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                      centre[2] + radius * np.cos(v), color="tab:orange", lw=0.5, alpha=0.6, label=label)


def _circle(centre_yz: np.ndarray, radius: float, label: str):
    from matplotlib.patches import Circle

    return Circle(tuple(centre_yz), radius, fill=True, facecolor="tab:orange", edgecolor="tab:orange", alpha=0.3, label=label)


@dataclass(frozen=True)
class AltitudeSeries:
    """What altitude.png draws: the end effector's altitude, the obstacle-free run's when there is one (else the
    reference's), the trigger moment or why there is none."""

    t_s: np.ndarray  # (K,) [s]
    altitude_m: np.ndarray  # (K,) end-effector z [m] (W)
    reference_altitude_m: np.ndarray  # (K,) the reference's z [m]
    baseline_t_s: np.ndarray | None  # the obstacle-free twin run's times [s]
    baseline_altitude_m: np.ndarray | None  # and its end-effector z [m]
    trigger_time_s: float | None
    trigger_note: str | None  # why there is no trigger moment


def altitude_series(result: RunResult) -> AltitudeSeries:
    """The altitude figure's data; its maximum is the metrics' highest altitude, its trigger theirs."""
    tr, base, m = result.trace, result.baseline, result.metrics
    return AltitudeSeries(tr.t_s, tr.ee_pos_W[:, 2], tr.ref_pos_W[:, 2], None if base is None else base.t_s,
                          None if base is None else base.ee_pos_W[:, 2], m.get("trigger_time_s"),
                          m.get("trigger_time_note"))


def _draw_altitude(fig, result: RunResult) -> None:
    """End-effector altitude with and without the obstacle (or the reference's), and the trigger moment."""
    s = altitude_series(result)
    ax = fig.add_subplot()
    ax.plot(s.t_s, s.altitude_m, lw=2.0, label=f"end effector, highest {s.altitude_m.max():.4f} m")
    if s.baseline_t_s is not None and s.baseline_altitude_m is not None:
        ax.plot(s.baseline_t_s, s.baseline_altitude_m, ls="--", lw=1.5, label="without obstacle (baseline run)")
    else:
        ax.plot(s.t_s, s.reference_altitude_m, color="0.5", ls=":", lw=1.2, label="reference")
    if s.trigger_time_s is not None:
        ax.axvline(s.trigger_time_s, color="tab:red", ls=":", lw=1.5, label=f"trigger, t = {s.trigger_time_s:.2f} s")
    note = textwrap.fill(f"no trigger moment: {s.trigger_note}", 110) if s.trigger_time_s is None and s.trigger_note else ""
    if note:
        ax.set_title(note, fontsize=8, color="0.35")
    _time_axis(ax, s.t_s)
    ax.set_ylabel("end-effector altitude z [m] (W)")
    ax.legend(fontsize=9, loc="best")
    lay_out(fig, Margins(top_in=0.42 + (0.17 * len(note.splitlines()) + 0.05 if note else 0.0)))


FIGURES = (  # in the order write_figures writes them
    FigureSpec("safety_H.png", WIDE, _draw_safety),
    FigureSpec("decay_rates.png", WIDE, _draw_decay_rates),
    FigureSpec("obstacle_velocity.png", TALL, _draw_obstacle_velocity),
    FigureSpec("tracking_errors.png", TALL, _draw_tracking_errors),
    FigureSpec("joint_velocities.png", WIDE, _draw_joint_velocities),
    FigureSpec("trajectory.png", (13.0, 5.5), _draw_trajectory),
    FigureSpec("altitude.png", WIDE, _draw_altitude),
)
