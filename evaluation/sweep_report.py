"""What a sweep's table says: collision rates by obstacle-speed band with confidence intervals, the recommended
FASM configuration, the seeds of every collision, and the figures (summary.md, summary.json and PNGs)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from fasm.provenance import provenance

SPEED_BANDS_M_S = (0.0, 0.05, 0.10, 0.15, 0.25, 0.35, 0.50)  # band k: (edge k, edge k+1]; the first includes 0
TARGET_SPEED_M_S = 0.15  # the paper's fast case: the recommended FASM must not collide in escapable runs up to it


def band_labels() -> list[str]:
    """The obstacle-speed bands as text, e.g. "0.00-0.05" [m/s]."""
    e = SPEED_BANDS_M_S
    return [f"{e[k]:.2f}-{e[k + 1]:.2f}" for k in range(len(e) - 1)]


def band_of(speed_m_s: float) -> int:
    """The band index of an obstacle speed; speeds past the last edge join the last band."""
    k = int(np.searchsorted(SPEED_BANDS_M_S, speed_m_s, side="left")) - 1
    return min(max(k, 0), len(SPEED_BANDS_M_S) - 2)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a rate k/n (sound at k = 0, where the normal approximation says [0, 0])."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _flag(v) -> bool:
    return v in (True, "1", 1)


def _num(v) -> float | None:
    if v in (None, ""):
        return None
    return float(v)


def _overshoot(row: dict) -> bool:
    """The run left the joint box (the column's name before it was joint_box_overshoot: joint_limits_violated)."""
    return _flag(row.get("joint_box_overshoot", row.get("joint_limits_violated")))


def summarise(rows: list[dict], timings: list[dict], controllers: list[str]) -> dict:
    """Per controller: the whole picture, and per speed band the collision rate in escapable runs."""
    nb = len(SPEED_BANDS_M_S) - 1
    solve = {c: [] for c in controllers}
    for t in timings:
        if t["controller"] in solve:
            solve[t["controller"]].append((_num(t["solve_median_ms"]), _num(t["solve_p99_ms"])))
    out: dict = {"bands": band_labels(), "controllers": {}}
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        esc = [r for r in mine if _flag(r["escapable"])]
        hit = [r for r in esc if _flag(r["collided"])]
        bands = []
        for b in range(nb):
            inb = [r for r in esc if band_of(float(r["max_speed_m_s"])) == b]
            k = sum(_flag(r["collided"]) for r in inb)
            kp = sum(_flag(r.get("collided_points")) for r in inb)
            lo, hi = wilson_interval(k, len(inb))
            plo, phi = wilson_interval(kp, len(inb))
            bands.append({"runs": len(inb), "collisions": k, "rate": k / len(inb) if inb else None, "ci95": [lo, hi],
                          "collisions_points": kp, "rate_points": kp / len(inb) if inb else None,
                          "ci95_points": [plo, phi]})
        min_h = [float(r["min_h_m"]) for r in esc if r["min_h_m"] not in (None, "")]
        body = [v for r in esc if (v := _num(r.get("min_body_clearance_m"))) is not None]
        hit_points = [r for r in esc if _flag(r.get("collided_points"))]
        goal = [_num(r["time_to_goal_s"]) for r in esc]
        reached = [g for g in goal if g is not None]
        lo, hi = wilson_interval(len(hit), len(esc))
        out["controllers"][c] = {
            "runs": len(mine), "escapable": len(esc), "collisions_escapable": len(hit),
            "rate_escapable": len(hit) / len(esc) if esc else None, "ci95": [lo, hi],
            "collisions_all": sum(_flag(r["collided"]) for r in mine),
            "collision_runs_escapable": sorted(int(r["run"]) for r in hit),
            "collision_runs_inescapable": sorted(int(r["run"]) for r in mine if _flag(r["collided"]) and not _flag(r["escapable"])),
            "collisions_points_escapable": len(hit_points),
            "rate_points_escapable": len(hit_points) / len(esc) if esc else None,
            "collisions_fixed_link": sum(_flag(r.get("collided_fixed_link")) for r in mine),
            "joint_box_overshoots": sum(_overshoot(r) for r in mine),
            "median_min_h_m": float(np.median(min_h)) if min_h else None,
            "median_min_body_clearance_m": float(np.median(body)) if body else None,
            "reached_goal": len(reached), "median_time_to_goal_s": float(np.median(reached)) if reached else None,
            "runs_with_braking": sum(int(r["infeasible_steps"]) > 0 for r in mine),
            "median_solve_ms": float(np.median([s[0] for s in solve[c]])) if solve[c] else None,
            "median_solve_p99_ms": float(np.median([s[1] for s in solve[c]])) if solve[c] else None,
            "bands": bands,
        }
    out["recommended"] = recommend(out, controllers, rows)
    return out


FACTORS = (("sensor_noise_m", "sensor noise std [mm]", 1e3), ("delay_s", "actuation delay [ms]", 1e3),
           ("sensor_rate_hz", "sensor rate [Hz]", 1.0), ("sensor_latency_s", "sensor latency [ms]", 1e3),
           ("n_obstacles", "obstacles", 1.0), ("plant", "plant", None),
           ("starts_inside_margin", "whether an obstacle starts inside the observer margin", None))


def factor_tables(rows: list[dict], controllers: list[str]) -> list[str]:
    """Collision rate in escapable runs against each other drawn factor: three equal-width bins of its range."""
    esc = [r for r in rows if _flag(r["escapable"])]
    lines = []
    for key, title, scale in FACTORS:
        if scale is None:
            bins = sorted({str(r[key]) for r in esc})
            member = [lambda r, v=v, key=key: str(r[key]) == v for v in bins]
            names = bins
        else:
            values = sorted({float(r[key]) for r in esc})
            if not values:
                continue
            if key == "n_obstacles":
                edges = [v - 0.5 for v in values] + [values[-1] + 0.5]
            else:
                lo, hi = values[0], values[-1]
                edges = list(np.linspace(lo, hi + 1e-12, 4)) if hi > lo else [lo, hi + 1e-12]
            member = [lambda r, a=a, b=b, key=key: a <= float(r[key]) < b for a, b in zip(edges[:-1], edges[1:])]
            names = ([f"{int(round(a + 0.5))}" for a in edges[:-1]] if key == "n_obstacles" else
                     [f"{a * scale:.1f}-{b * scale:.1f}" for a, b in zip(edges[:-1], edges[1:])])
        lines += ["", f"By {title} (escapable runs, collisions / runs):", "",
                  "| controller | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for c in controllers:
            mine = [r for r in esc if r["controller"] == c]
            cells = []
            for test in member:
                sub = [r for r in mine if test(r)]
                k = sum(_flag(r["collided"]) for r in sub)
                cells.append(f"{k}/{len(sub)} {_pct(k / len(sub) if sub else None)}")
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines


def recommend(summary: dict, controllers: list[str], rows: list[dict]) -> dict | None:
    """The FASM configuration with the fewest collisions in escapable runs; ties go to the faster approach."""
    kinds = {r["controller"]: r["kind"] for r in rows}
    fasm = [c for c in controllers if kinds.get(c) == "fasm"]
    if not fasm:
        return None
    s = summary["controllers"]
    best = min(fasm, key=lambda c: (s[c]["collisions_escapable"], s[c]["median_time_to_goal_s"] or math.inf))
    slow = [b for b, label in enumerate(band_labels()) if SPEED_BANDS_M_S[b + 1] <= TARGET_SPEED_M_S + 1e-12]
    slow_hits = sum(s[best]["bands"][b]["collisions"] for b in slow)
    slow_runs = sum(s[best]["bands"][b]["runs"] for b in slow)
    baselines = [c for c in controllers if kinds.get(c) == "mpc-dc"]
    versus = {}  # per band: "lower" than every MPC-DC, "equal" (the best MPC-DC's rate), or "higher"
    for b, label in enumerate(band_labels()):
        mine = s[best]["bands"][b]["rate"]
        theirs = [s[m]["bands"][b]["rate"] for m in baselines if s[m]["bands"][b]["rate"] is not None]
        if mine is None or not theirs:
            versus[label] = "no runs"
        else:
            versus[label] = "lower" if mine < min(theirs) else ("equal" if mine == min(theirs) else "higher")
    return {"controller": best, "escapable_runs_up_to_target": slow_runs, "collisions_up_to_target": slow_hits,
            "target_speed_m_s": TARGET_SPEED_M_S, "versus_mpc_dc_by_band": versus}


def _pct(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f} %"


PAPER_PERIOD_MS = 40.0  # the paper's control period (ts = 0.04 s): a step longer than this misses it
STEAL_MARK_PERCENT = 5.0  # a run that lost more of the machine's CPU time than this to the hypervisor is flagged


def timing_table(rows: list[dict], timings: list[dict], controllers: list[str]) -> list[str]:
    """The step time by the number of obstacles, over every run: each run's p99 step [ms], its median, 90th
    percentile and maximum over the runs, how many runs' p99 is longer than the paper's control period, and the
    longest single step (where timing.csv has its column; a table without it says nothing of it)."""
    n_obs = {(str(r["run"]), r["controller"]): int(float(r["n_obstacles"])) for r in rows}
    counts = sorted(set(n_obs.values()))
    if not counts:
        return []
    with_max = sum(_num(t.get("step_max_ms")) is not None for t in timings)
    longest = ("" if not with_max else ", and the longest single step of them all" +
               ("" if with_max == len(timings) else f" (of the {with_max} runs whose timing.csv row has it)"))
    lines = ["", f"Step time by the number of obstacles (every run; per run its p99 step [ms]): median / 90th percentile "
             f"/ max over the runs, the runs whose p99 is over {PAPER_PERIOD_MS:.0f} ms (the paper's period){longest}:", "",
             "| controller | " + " | ".join(f"{k} obstacle{'s' if k > 1 else ''}" for k in counts) + " |",
             "|---|" + "---|" * len(counts)]
    for c in controllers:
        cells = []
        for k in counts:
            runs = [t for t in timings if t["controller"] == c and n_obs.get((str(t["run"]), c)) == k]
            p99 = np.array([v for t in runs if (v := _num(t["step_p99_ms"])) is not None], dtype=float)
            worst = [v for t in runs if (v := _num(t.get("step_max_ms"))) is not None]
            cells.append("-" if p99.size == 0 else
                         f"{np.median(p99):.1f} / {np.percentile(p99, 90):.1f} / {p99.max():.1f}; "
                         f"{int((p99 > PAPER_PERIOD_MS).sum())} of {p99.size} over"
                         + (f"; longest step {max(worst):.1f}" if worst else ""))
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    steal = np.array([v for t in timings if (v := _num(t.get("cpu_steal_percent"))) is not None], dtype=float)
    if steal.size:
        lines += ["", f"CPU time taken by the hypervisor during a run (column cpu_steal_percent of timing.csv): median "
                  f"{np.median(steal):.1f} %, max {steal.max():.1f} %, {int((steal > STEAL_MARK_PERCENT).sum())} of "
                  f"{steal.size} runs over {STEAL_MARK_PERCENT:.0f} % (their times say more about the machine than about "
                  f"the controller)."]
    return lines


def summary_markdown(spec_name: str, seed: int, summary: dict, command: str, rows: list[dict],
                     timings: list[dict] | None = None, computed: tuple[int, float] | None = None) -> str:
    """summary.md: the collision rates by speed band, the recommendation, the factor tables and the run lists."""
    s, bands = summary["controllers"], summary["bands"]
    wall = "" if computed is None else f" {computed[0]} runs computed in {computed[1]:.0f} s, {len(rows) - computed[0]} resumed."
    lines = [f"Sweep `{spec_name}` (seed {seed}), written by `{command}`.{wall}", "",
             "A collision is the body's: a link shape of the robot (its collision mesh, MuJoCo) inside an obstacle; the "
             "barrier points' (min h < 0) are counted beside it. A fixed-link collision is one of the base or the "
             "shoulder, which no joint moves away.", "",
             "| controller | runs | escapable | collisions (escapable) | rate [95 % CI] | collisions (all) | "
             "point collisions (escapable) | fixed-link collisions | joint box overshoots | median min body clearance [cm] | "
             "median min h [cm] | reached goal | median time to goal [s] | runs with braking | median solve / p99 [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c, v in s.items():
        ci = f"{_pct(v['rate_escapable'])} [{100 * v['ci95'][0]:.1f}, {100 * v['ci95'][1]:.1f}]"
        mh = "-" if v["median_min_h_m"] is None else f"{100 * v['median_min_h_m']:.2f}"
        tg = "-" if v["median_time_to_goal_s"] is None else f"{v['median_time_to_goal_s']:.2f}"
        so = "-" if v["median_solve_ms"] is None else f"{v['median_solve_ms']:.3f} / {v['median_solve_p99_ms']:.2f}"
        mb = "-" if v["median_min_body_clearance_m"] is None else f"{100 * v['median_min_body_clearance_m']:.2f}"
        lines.append(f"| {c} | {v['runs']} | {v['escapable']} | {v['collisions_escapable']} | {ci} | {v['collisions_all']} | "
                     f"{v['collisions_points_escapable']} | {v['collisions_fixed_link']} | {v['joint_box_overshoots']} | {mb} | "
                     f"{mh} | {v['reached_goal']} | {tg} | {v['runs_with_braking']} | {so} |")
    for title, key in (("the body's", ""), ("the barrier points'", "_points")):
        lines += ["", f"Collision rate in escapable runs by the fastest obstacle's speed [m/s], {title} verdict: "
                  "collisions / runs, rate [95 % Wilson interval].", "", "| controller | " + " | ".join(bands) + " |",
                  "|---|" + "---|" * len(bands)]
        for c, v in s.items():
            cells = [f"{b['collisions' + key]}/{b['runs']} {_pct(b['rate' + key])} [{100 * b['ci95' + key][0]:.1f}, "
                     f"{100 * b['ci95' + key][1]:.1f}]" for b in v["bands"]]
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += factor_tables(rows, list(s))
    lines += timing_table(rows, timings or [], list(s))
    rec = summary.get("recommended")
    if rec:
        versus = ", ".join(f"{band}: {word}" for band, word in rec["versus_mpc_dc_by_band"].items())
        against = (f" Its collision rate against the best MPC-DC's, by band [m/s]: {versus}."
                   if any(word != "no runs" for word in rec["versus_mpc_dc_by_band"].values()) else "")
        lines += ["", f"Recommended FASM configuration: **{rec['controller']}** (fewest collisions in escapable runs). "
                  f"Up to {rec['target_speed_m_s']} m/s: {rec['collisions_up_to_target']} collisions in "
                  f"{rec['escapable_runs_up_to_target']} escapable runs." + against]
    lines += ["", "Runs with a collision (run index; `fasm sweep SWEEP --replay RUN --controller LABEL` reruns one "
              "with figures):", ""]
    for c, v in s.items():
        esc = ", ".join(map(str, v["collision_runs_escapable"])) or "none"
        ine = ", ".join(map(str, v["collision_runs_inescapable"])) or "none"
        lines.append(f"- {c}: escapable: {esc}; inescapable: {ine}")
    return "\n".join(lines) + "\n"


def write_report(out: Path, spec_name: str, seed: int, rows: list[dict], timings: list[dict], controllers: list[str],
                 command: str, computed: tuple[int, float] | None = None) -> dict:
    """`computed`: how many runs this call computed and in how long [s] (the rest were resumed), kept with the tables."""
    summary = summarise(rows, timings, controllers)
    if computed is not None:
        summary["computed_runs"], summary["computed_in_s"] = computed[0], round(computed[1], 1)
    meta = out / "sweep.json"  # the resolved sweep: its spec, seed and controllers
    stamped = {**summary, "provenance": provenance(meta.read_text() if meta.is_file() else None)}
    (out / "summary.json").write_text(json.dumps(stamped, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(spec_name, seed, summary, command, rows, timings, computed))
    write_figures(out, summary, rows, timings, controllers)
    return summary


def write_figures(out: Path, summary: dict, rows: list[dict], timings: list[dict], controllers: list[str]) -> list[Path]:
    """collision_rate.png and distributions.png in `out`; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    e = np.array(SPEED_BANDS_M_S)
    centres = 0.5 * (e[:-1] + e[1:])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, c in enumerate(controllers):
        bands = summary["controllers"][c]["bands"]
        x = centres + (k - len(controllers) / 2) * 0.003  # side by side, not on top of each other
        rate = np.array([np.nan if b["rate"] is None else 100 * b["rate"] for b in bands])
        lo = np.array([100 * b["ci95"][0] for b in bands])
        hi = np.array([100 * b["ci95"][1] for b in bands])
        err = [np.maximum(np.nan_to_num(rate - lo), 0.0), np.maximum(np.nan_to_num(hi - rate), 0.0)]  # 0 <= rounding
        ax.errorbar(x, rate, yerr=err, marker="o", capsize=3, label=c)
    ax.axvline(TARGET_SPEED_M_S, color="grey", ls=":", lw=1)
    ax.set_xlabel("fastest obstacle speed [m/s] (band centres)")
    ax.set_ylabel("collision rate, escapable runs [%]")
    ax.set_title("Collision rate by obstacle speed (95 % Wilson intervals)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(_save(fig, out / "collision_rate.png", plt))

    esc = [r for r in rows if _flag(r["escapable"])]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    data = [[100 * float(r["min_h_m"]) for r in esc if r["controller"] == c and r["min_h_m"] not in (None, "")] for c in controllers]
    axes[0].boxplot(data, showfliers=True, flierprops={"markersize": 2})
    axes[0].axhline(0.0, color="tab:red", lw=1)
    axes[0].set_ylabel("min h over the run [cm] (escapable runs)")
    axes[0].set_title("Closest approach")
    goal = [[_num(r["time_to_goal_s"]) for r in esc if r["controller"] == c] for c in controllers]
    axes[1].boxplot([[g for g in gs if g is not None] or [np.nan] for gs in goal], showfliers=True, flierprops={"markersize": 2})
    for k, gs in enumerate(goal):
        missed = sum(g is None for g in gs)
        axes[1].annotate(f"{missed} not", (k + 1, 0.02), xycoords=("data", "axes fraction"), ha="center", fontsize=7)
    axes[1].set_ylabel("time to come near the goal [s]")
    axes[1].set_title("Time to reach the goal (escapable runs)")
    solve = [[_num(t["solve_p99_ms"]) for t in timings if t["controller"] == c] for c in controllers]
    axes[2].boxplot(solve, showfliers=True, flierprops={"markersize": 2})
    axes[2].set_yscale("log")
    axes[2].set_ylabel("p99 solve time of a run [ms]")
    axes[2].set_title("Solve time (measured; varies with load)")
    for ax in axes:
        ax.set_xticks(range(1, len(controllers) + 1), controllers, rotation=30, ha="right", fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    written.append(_save(fig, out / "distributions.png", plt))
    return written


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def compare_sweeps(a: Path, b: Path) -> tuple[str, int]:
    """Two sweep folders run for run (the same sweep computed by two builds, say): per controller label in both,
    the collision verdicts that differ, how far min h moved, the goal and joint-box counts, and both timing tables.
    Returns the text and the number of (run, controller) pairs whose collision verdict differs."""
    from fasm.errors import ConfigError
    from fasm.evaluation.sweep import read_csv

    tables = {}
    for folder in (a, b):
        for name in ("runs.csv", "timing.csv"):
            if not (folder / name).is_file():
                raise ConfigError(f"{folder / name} not found: give two folders written by `fasm sweep`")
        tables[folder] = (read_csv(folder / "runs.csv"), read_csv(folder / "timing.csv"))
    (rows_a, timing_a), (rows_b, timing_b) = tables[a], tables[b]
    by_a = {(str(r["run"]), r["controller"]): r for r in rows_a}
    by_b = {(str(r["run"]), r["controller"]): r for r in rows_b}
    labels_a = list(dict.fromkeys(r["controller"] for r in rows_a))
    labels_b = list(dict.fromkeys(r["controller"] for r in rows_b))
    labels = [c for c in labels_a if any(k[1] == c and k in by_b for k in by_a)]
    if not labels:
        raise ConfigError(f"{a} and {b} share no run of any controller label: nothing to compare")
    lines = [f"Sweep folders compared run for run: A = {a}, B = {b}."]
    only = [f"only in {name}: {', '.join(c for c in mine if c not in labels)}"
            for name, mine in (("A", labels_a), ("B", labels_b)) if any(c not in labels for c in mine)]
    if only:
        lines.append("Controller labels without a run in both, left out: " + "; ".join(only) + ".")
    lines += ["",
             "| controller | runs in both | verdicts that differ | min h moved > 1 um / > 1 mm | largest move [mm] | "
             "escapable collisions A / B | reached goal A / B | joint box overshot A / B |",
             "|---|---|---|---|---|---|---|---|"]
    differing = 0
    for c in labels:
        keys = sorted((k for k in by_a if k[1] == c and k in by_b), key=lambda k: int(k[0]))
        flips = [k[0] for k in keys if _flag(by_a[k]["collided"]) != _flag(by_b[k]["collided"])]
        differing += len(flips)
        moved = np.array([abs(ha - hb) for k in keys if (ha := _num(by_a[k]["min_h_m"])) is not None
                          and (hb := _num(by_b[k]["min_h_m"])) is not None] or [0.0])
        counts = {side: (sum(_flag(by[k]["collided"]) and _flag(by[k]["escapable"]) for k in keys),
                         sum(_num(by[k]["time_to_goal_s"]) is not None for k in keys),
                         sum(_overshoot(by[k]) for k in keys)) for side, by in (("a", by_a), ("b", by_b))}
        (esc_a, goal_a, box_a), (esc_b, goal_b, box_b) = counts["a"], counts["b"]
        lines.append(f"| {c} | {len(keys)} | {len(flips)}{' (runs ' + ', '.join(flips) + ')' if flips else ''} | "
                     f"{int((moved > 1e-6).sum())} / {int((moved > 1e-3).sum())} | {1e3 * moved.max():.2f} | "
                     f"{esc_a} / {esc_b} | {goal_a} / {goal_b} | {box_a} / {box_b} |")
    for name, rows, timings in (("A", rows_a, timing_a), ("B", rows_b, timing_b)):
        lines += ["", f"{name}:"] + timing_table(rows, timings, labels)
    return "\n".join(lines) + "\n", differing
