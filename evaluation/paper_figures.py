"""The paper's figures side by side, from `fasm reproduce`'s runs: Experiment 1's true h(t) of FASM and MPC-DC
against each fast obstacle, and Experiments 2 and 3's end-effector altitude, H at the end effector and gamma_e over
time for the three P_gamma.

`run_series` reduces a run to the curves these figures draw (small: a worker process returns it), `exp1_panels` and
`p_gamma_view` choose what each panel shows; the `draw_*` functions only draw that.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fasm.metrics import RunResult
from fasm.recorder.figures import CM, AltitudeSeries, Margins, SafetySeries, altitude_series, lay_out, safety_series

DPI = 110
EXP1_KINDS = ("fasm", "mpc-dc")  # the paper's comparison (cbf-fixed is ours; its run keeps its own figures)
LABELS = {"fasm": "FASM", "mpc-dc": "MPC-DC", "cbf-fixed": "CBF, fixed gamma"}
P_GAMMA_PAD_S = 2.0  # the P_gamma figures run this long past the last encounter


@dataclass(frozen=True)
class RunSeries:
    """One run's curves for the side-by-side figures."""

    scenario: str
    kind: str
    horizon: int
    p_gamma: float
    safety: SafetySeries | None  # true h and the controller's H [cm], the encounter (None without obstacles)
    altitude: AltitudeSeries  # end-effector altitude, the obstacle-free run's, the trigger moment
    H_e_cm: np.ndarray  # (K,) the controller's H at the end effector, nearest obstacle [cm] (NaN before an estimate)
    gamma_e: np.ndarray  # (K,) the end effector's decay rate for that obstacle (NaN before an estimate)

    @property
    def label(self) -> str:
        return f"{LABELS.get(self.kind, self.kind)}, N = {self.horizon}"


def run_series(result: RunResult) -> RunSeries:
    """The curves of one run; gamma_e's maximum is the metrics' max_gamma_e with one obstacle."""
    tr, c = result.trace, result.scenario.cell.controller
    K = len(tr.t_s)
    if tr.H_m.shape[1]:
        H_e = np.where(np.isfinite(tr.H_m[:, :, 0]), tr.H_m[:, :, 0], np.inf)  # (K, M)
        nearest = np.argmin(H_e, axis=1)
        H_e_cm = np.take_along_axis(H_e, nearest[:, None], axis=1)[:, 0] * CM
        gamma_e = np.take_along_axis(tr.gamma[:, :, 0], nearest[:, None], axis=1)[:, 0]
        H_e_cm = np.where(np.isfinite(H_e_cm), H_e_cm, np.nan)
    else:
        H_e_cm, gamma_e = np.full(K, np.nan), np.full(K, np.nan)
    return RunSeries(result.scenario.name, c.kind, c.horizon, c.p_gamma, safety_series(result), altitude_series(result),
                     H_e_cm, gamma_e)


@dataclass(frozen=True)
class Exp1Panel:
    """One scenario of Experiment 1: its FASM and MPC-DC runs, one zoom for all of them."""

    scenario: str
    runs: tuple[RunSeries, ...]
    window_s: tuple[float, float]  # the union of the runs' encounters [s]
    ylim_cm: tuple[float, float]  # the union of their zooms [cm]
    r_d_cm: float


def exp1_panels(series: list[RunSeries]) -> list[Exp1Panel]:
    """One panel per scenario, in the order of the runs, holding its FASM and MPC-DC runs."""
    panels = []
    for scenario in dict.fromkeys(s.scenario for s in series):
        runs = tuple(s for s in series if s.scenario == scenario and s.kind in EXP1_KINDS and s.safety is not None)
        if not runs:
            continue
        safeties = [s.safety for s in runs if s.safety is not None]
        window = (min(s.window_s[0] for s in safeties), max(s.window_s[1] for s in safeties))
        ylim = (min(s.ylim_cm[0] for s in safeties), max(s.ylim_cm[1] for s in safeties))
        panels.append(Exp1Panel(scenario, runs, window, ylim, safeties[0].r_d_cm))
    return panels


def p_gamma_view(series: list[RunSeries]) -> tuple[float, float]:
    """The time range [s] of the P_gamma figures: from the start (the trigger moments) to past the last encounter."""
    ends = [s.safety.window_s[1] for s in series if s.safety is not None]
    t_end = max(float(s.altitude.t_s[-1]) for s in series)
    return 0.0, min(t_end, max(ends) + P_GAMMA_PAD_S) if ends else t_end


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    """The figure as a 256-colour PNG: line plots lose nothing visible and the file a third of its size."""
    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=DPI, format="png")
    buffer.seek(0)
    with Image.open(buffer) as image:
        image.convert("RGB").quantize(256).save(path, optimize=True)
    return path


def draw_exp1(series: list[RunSeries], path: Path) -> Path:
    """exp1_h.png: h(t) [cm] of FASM and MPC-DC at the encounter, one panel per obstacle, min h marked."""
    plt = _pyplot()
    panels = exp1_panels(series)
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.6), dpi=DPI, squeeze=False)
    lay_out(fig, Margins(top_in=0.65, wgap_in=0.8))  # the suptitle and the panels' titles
    try:
        for ax, panel in zip(axes[0], panels):
            ax.axhspan(panel.ylim_cm[0], 0.0, color="0.5", alpha=0.15, lw=0, label="h < 0: collision")
            ax.axhline(0.0, color="tab:red", lw=1.0)
            ax.axhline(panel.r_d_cm, color="tab:green", ls="--", lw=1.0, label=f"h = $r_d$ = {panel.r_d_cm:.2f} cm (H = 0)")
            for run, color in zip(panel.runs, ("k", "tab:orange", "tab:purple", "tab:blue")):
                s = run.safety
                if s is None:  # exp1_panels keeps only runs with obstacles
                    continue
                ax.plot(s.t_s, s.h_cm, color=color, lw=2.0 if run.kind == "fasm" else 1.4,
                        label=f"{run.label}: min h {s.min_h_cm:.2f} cm")
                ax.scatter([s.t_min_s], [s.min_h_cm], color=color, marker="v", s=45, zorder=4)
            ax.set(xlim=panel.window_s, ylim=panel.ylim_cm, xlabel="time t [s]", ylabel="safety distance h [cm]",
                   title=panel.scenario)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="upper right")
        fig.suptitle("Experiment 1: FASM against MPC-DC, the closest point's h at the encounter")
        _save(fig, path)
    finally:
        plt.close(fig)
    return path


def draw_p_gamma(series: list[RunSeries], title: str, path: Path) -> Path:
    """expN_altitude_gamma.png: end-effector altitude (trigger moments marked), H at the end effector [cm] and
    gamma_e over time, one curve per P_gamma."""
    plt = _pyplot()
    view = p_gamma_view(series)
    fig, (alt, H_ax, g_ax) = plt.subplots(3, 1, figsize=(8.0, 8.0), sharex=True, dpi=DPI,
                                          height_ratios=(1.3, 1.0, 1.0))
    lay_out(fig, Margins(hgap_in=0.2))
    try:
        base = series[0].altitude
        if base.baseline_t_s is not None and base.baseline_altitude_m is not None:
            alt.plot(base.baseline_t_s, base.baseline_altitude_m, color="0.4", ls="--", lw=1.2, label="without obstacle")
        for run, color in zip(series, ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
            a = run.altitude
            name = f"$P_\\gamma$ = {run.p_gamma:g}"
            trigger = "no trigger" if a.trigger_time_s is None else f"trigger {a.trigger_time_s:.2f} s (dotted)"
            alt.plot(a.t_s, a.altitude_m, color=color, lw=1.8,
                     label=f"{name}: highest {a.altitude_m.max():.4f} m, {trigger}")
            if a.trigger_time_s is not None:
                alt.axvline(a.trigger_time_s, color=color, ls=":", lw=1.3)
                alt.scatter([a.trigger_time_s], [np.interp(a.trigger_time_s, a.t_s, a.altitude_m)], color=color,
                            marker="o", s=25, zorder=4)
            H_ax.plot(a.t_s, run.H_e_cm, color=color, lw=1.5, label=name)
            finite = run.gamma_e[np.isfinite(run.gamma_e)]
            g_ax.plot(a.t_s, run.gamma_e, color=color, lw=1.5,
                      label=f"{name}: max {finite.max():.4f}" if len(finite) else name)
        H_ax.axhline(0.0, color="tab:red", lw=1.0)
        alt.set_ylabel("end-effector altitude z [m]")
        H_ax.set_ylabel("H($x_e$, o) [cm]")
        g_ax.set(ylabel="decay rate $\\gamma_e$", xlabel="time t [s]", xlim=view)
        in_view = [run.H_e_cm[(run.altitude.t_s <= view[1]) & np.isfinite(run.H_e_cm)] for run in series]
        top = max((float(h.max()) for h in in_view if len(h)), default=1.0)
        H_ax.set_ylim(min(0.0, *(float(h.min()) for h in in_view if len(h))) - 2.0, top * 1.05)
        for ax in (alt, H_ax, g_ax):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
        t_end = max(float(run.altitude.t_s[-1]) for run in series)
        fig.suptitle(f"{title} (the first {view[1]:.0f} s of {t_end:.0f} s)")
        _save(fig, path)
    finally:
        plt.close(fig)
    return path
