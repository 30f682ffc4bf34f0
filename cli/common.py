"""What the command groups share: progress on stderr, the run summary, the robot's keys, the caps flags, `fasm
--version`, and the command-line convention's helpers (fasm.command_line: deprecated spellings, SCENARIO)."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any, Callable

from fasm.command_line import deprecated, scenario_argument, warn_deprecated

if TYPE_CHECKING:
    from fasm.cell import Cap, Cell
    from fasm.keys import Keys

__all__ = ["VersionAction", "add_overrides", "add_rt_priority", "add_stack_rt_priority", "cap_flags", "controller_kinds",
           "deprecated", "holds_text", "keys", "overrides", "progress", "scenario_argument", "summary_text",
           "version_text", "warn_deprecated"]


def version_text() -> str:
    """`fasm --version`: the version, then the provenance line (the git commit of the source and the machine)."""
    from fasm.provenance import fasm_version, git_commit, machine_line

    return f"fasm {fasm_version()}\ncommit {git_commit()}; {machine_line()}"


class VersionAction(argparse.Action):
    """--version: print version_text() and exit; the commit is looked up only when asked for."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(version_text())
        parser.exit()


def controller_kinds() -> tuple[str, ...]:
    """The controller kinds a --controller flag takes (fasm.controller_config's)."""
    from fasm.controller_config import CONTROLLER_KINDS

    return tuple(CONTROLLER_KINDS)


def add_overrides(parser: argparse.ArgumentParser, what: str = "the scenario's") -> None:
    """--controller, --horizon, --p-gamma and --set: overrides of keys of the file a command runs, read by
    `overrides` into one list of settings (fasm.scenario.apply_settings applies them to the file's table)."""
    parser.add_argument("--controller", choices=controller_kinds(), help=f"override {what} controller: fasm (flexible "
                        "decay rates), mpc-dc (distance constraint H >= 0), cbf-fixed (CBF with a fixed decay rate)")
    parser.add_argument("--horizon", type=int, metavar="N", help="override the prediction horizon, in steps of ts")
    parser.add_argument("--p-gamma", type=float, metavar="P", help="override the penalty P_gamma on the end-effector "
                        "decay rate")
    parser.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                        help=f"set one key of {what} task, controller, observer, plant or sensor table, the value in "
                        "TOML (e.g. --set sensor.noise_std_m=0 --set controller.fallback='\"brake\"'); repeatable")


def overrides(args: argparse.Namespace) -> tuple[str, ...]:
    """The settings ("section.key=value") that `add_overrides`' flags (and --delay-s, where a command has it) give:
    every --set in turn, then the flags, which win over a --set of the same key."""
    from fasm.scenario import flag_settings

    flags = flag_settings(controller=args.controller, horizon=args.horizon, p_gamma=args.p_gamma,
                          delay_s=getattr(args, "delay_s", None))
    return (*(args.set or ()), *flags)


def progress(label: str) -> Callable[[int, int], None]:
    """A progress callback printing to stderr: a live bar on a terminal, a line every 25 % otherwise."""
    tty = sys.stderr.isatty()
    state = {"last": -1}

    def report(done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if tty:
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{label} [{bar:<25}] {pct:3d}%")
            if done >= total:
                sys.stderr.write("\n")
        elif pct // 25 != state["last"] // 25 or done >= total:
            sys.stderr.write(f"{label}: {pct}%\n")
        state["last"] = pct
        sys.stderr.flush()

    return report


def summary_text(m: dict[str, Any], wall_s: float | None = None) -> str:
    """The few lines a run's metrics (`fasm experiment`'s metrics.json) are summed up in."""
    c = m["controller"]
    trig = "-" if m["trigger_time_s"] is None else f"{m['trigger_time_s']:.2f} s"
    gmax = "-" if m["max_gamma_e"] is None else f"{m['max_gamma_e']:.4f}"
    min_h = "-" if m["min_h_m"] is None else f"{m['min_h_m'] * 100:.2f} cm"
    body = "-" if m.get("min_body_clearance_m") is None else f"{m['min_body_clearance_m'] * 100:.2f} cm ({m['closest_link']})"
    verdict = {True: "YES", False: "no", None: "not measured"}[m["collided"]]
    fixed = " (on the fixed " + str(m.get("fixed_link")) + ": no joint moves it away)" if m.get("collided_fixed_link") else ""
    step = m["step_time_ms"]
    lines = [
        f"{m['scenario']}: {c['kind']} N={c['horizon']} P_gamma={c['p_gamma']:g}, plant delay {m['plant']['delay_s'] * 1e3:.0f} ms"
        + (f", {m['steps']} steps in {wall_s:.1f} s" if wall_s is not None else ""),
        f"  collision of the body: {verdict}{fixed}   body clearance: {body}   infeasible steps: {m['infeasible_steps']}",
        f"  barrier points: collision {'YES' if m['collided_points'] else 'no'}   min h: {min_h}",
        f"  highest end-effector altitude: {m['max_ee_altitude_m']:.4f} m   trigger: {trig}   max gamma_e: {gmax}",
        f"  final error: {m['final_position_error_m'] * 1e3:.2f} mm, {m['final_orientation_error_rad']:.4f} rad   "
        f"max |u|: {m['max_abs_joint_velocity']:.3f} rad/s   joint box violated: {'YES' if m['joint_limits_violated'] else 'no'}",
        f"  controller step: median {step['median']:.3f} ms, p99 {step['p99']:.3f} ms, max {step['max']:.3f} ms",
    ]
    if m["trigger_time_s"] is None and m.get("trigger_time_note"):
        lines.insert(3, f"  no trigger moment: {m['trigger_time_note']}")
    lines[3:3] = holds_text(m)
    return "\n".join(lines)


def holds_text(m: dict[str, Any]) -> list[str]:
    """A real arm's holds beside the collision verdict: each interval with the cause that held it longest (and all
    its causes in turn), and how long the phantom obstacles waited; nothing for a run without a gateway (the sim)."""
    if "holds" not in m:
        return []
    holds = m["holds"]
    held = f"{len(holds)} time(s), {m.get('held_s', 0.0):.2f} s in all" if holds else "never"
    lines = [f"  arm held: {held}"]
    for h in holds:
        end = "the end" if h["end_s"] is None else f"{h['end_s']:.2f} s"
        steps = f" (in turn: {', '.join(f'{c} at {t:.2f} s' for c, t in h['causes'])})" if len(h["causes"]) > 1 else ""
        lines.append(f"    {h['start_s']:.2f} s to {end}: {h['cause']}: {h['message']}{steps}")
    if m.get("phantoms_waited_s") is not None:
        lines.append(f"  the phantom obstacles waited {m['phantoms_waited_s']:.2f} s for the arm and moved for "
                     f"{m['phantom_time_s']:.2f} s (only while it was ready; a real obstacle does not wait)")
    return lines


def keys(args: argparse.Namespace, cell: Cell | None = None) -> Keys:
    """The key expressions of the robot --robot names (default the cell's robot, ur5)."""
    from fasm.keys import Keys

    return Keys(args.robot or (cell.robot if cell is not None else "ur5"))


def cap_flags(args: argparse.Namespace, accel_flag: str) -> tuple[Cap | None, Cap | None]:
    """The caps given on the command line as fasm.cell.Cap (None where not given), each named by its flag."""
    from fasm.cell import Cap

    accel, speed = getattr(args, accel_flag.strip("-").replace("-", "_")), args.max_speed_rad_s
    return (None if accel is None else Cap(accel, accel_flag),
            None if speed is None else Cap(speed, "--max-speed-rad-s"))


def add_stack_rt_priority(parser: argparse.ArgumentParser) -> None:
    """--rt-priority for a command that starts the stack: it goes to the 500 Hz path's processes, not to this one."""
    parser.add_argument("--rt-priority", type=int, default=0, metavar="P", dest="stack_rt_priority",
                        help="run router, observer, controller and plant under SCHED_FIFO at priority P (1-99; needs "
                        "root or CAP_SYS_NICE; 0: the normal scheduler)")


def add_rt_priority(parser: argparse.ArgumentParser) -> None:
    """--rt-priority for a process on the 500 Hz path: this process itself."""
    parser.add_argument("--rt-priority", type=int, default=None, metavar="P",
                        help="run this process under SCHED_FIFO at priority P (1-99; needs root or CAP_SYS_NICE), so "
                        "the 500 Hz path preempts other work (default: $FASM_RT_PRIORITY, else 0, the normal scheduler)")
