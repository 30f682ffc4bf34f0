"""`fasm observer-bound`, `fasm body`, `fasm ur-emulator` and `fasm precompile`: the GPIO's error bound, the body
model's capsules, the UR controller emulator and the kernels' cache."""

from __future__ import annotations

import argparse
import json
from typing import Any

from fasm.cli.common import deprecated


def cmd_observer_bound(args: argparse.Namespace) -> int:
    """Print the GPIO error bound of the gains given as JSON."""
    from fasm.gpio_bound import GpioGains, gpio_bound

    bound = gpio_bound(GpioGains(tuple(args.alpha), args.ts_s, args.eta, args.delta_cm))
    print(json.dumps({
        "alpha": list(args.alpha), "ts_s": args.ts_s, "eta": args.eta, "delta_cm": args.delta_cm,
        "rho": bound.rho, "c1": bound.c1, "c2": bound.c2, "phi_0": bound.phi_0, "r_d": bound.r_d_m,
        "units": {"r_d": "m", "delta_cm": "cm", "ts_s": "s"},
    }, indent=2))
    return 0


def cmd_body(args: argparse.Namespace) -> int:
    """Print the body model's capsules against the collision meshes (and, with --fit, fitted anew)."""
    from fasm.body import body_capsules
    from fasm.evaluation.body_fit import check_capsules, fit_ur5

    capsules = fit_ur5() if args.fit else None
    fits = check_capsules(capsules) if capsules is not None else check_capsules()
    print("link               segment in the link's frame [m]                          radius [m]  capsule [L]  "
          "mesh hull [L]  overhead  farthest vertex inside [mm]")
    for f in fits:
        c = f.capsule
        print(f"{c.link:18s} {str(c.start_m):>24s} -> {str(c.end_m):<28s} {c.radius_m:8.4f}  {c.volume_m3 * 1e3:11.3f}  "
              f"{f.hull_volume_m3 * 1e3:13.3f}  {100 * f.overhead:7.0f} %  {-1e3 * f.max_vertex_distance_m:12.2f}")
    total = sum(f.capsule.volume_m3 for f in fits)
    hull = sum(f.hull_volume_m3 for f in fits)
    print(f"all moving links: capsules {total * 1e3:.2f} L against the meshes' hulls {hull * 1e3:.2f} L "
          f"(+{100 * (total / hull - 1):.0f} %); every mesh vertex inside: {all(f.max_vertex_distance_m <= 0 for f in fits)}")
    tool = body_capsules(args.tool_length_m, args.tool_radius_m)[0]
    if tool.link == "tool0":
        print(f"tool: {tool.length_m:.3f} m along tool0's z, radius {tool.radius_m:.3f} m ({tool.volume_m3 * 1e3:.3f} L)")
    if args.fit:
        print("fitted anew from the meshes; shared/body.py's UR5_LINK_CAPSULES holds the table the controller uses")
    if args.spheres:
        from fasm.evaluation.body_fit import compare_sphere_sets

        print("\nthe capsules against sphere sets that hold them (N = 5, three obstacles, the recommended options):")
        print("body                    elements  barrier rows  variables  volume [L]  step median / p99 [ms]")
        for row in compare_sphere_sets():
            print(f"{row['body']:22s}  {row['elements']:8d}  {row['barrier_rows']:12d}  {row['variables']:9d}  "
                  f"{row['volume_l']:10.2f}  {row['step_median_ms']:.3f} / {row['step_p99_ms']:.3f}")
    return 0


def add_body(sub: Any) -> None:
    """`fasm body`."""
    p = sub.add_parser("body", help="the body model's link capsules against the UR5's collision meshes",
                       description="Each moving link of the UR5 as the capsule the barriers keep clear with "
                       "robot_model = \"body\" (fasm.body): its segment in the link's frame, its radius, its volume "
                       "against the convex hull of the link's collision mesh in the example-robot-data wheel (what MuJoCo "
                       "measures), and how far inside the surface the farthest mesh vertex lies.")
    p.add_argument("--fit", action="store_true", help="fit the capsules anew from the meshes (about 10 s) and show those")
    p.add_argument("--spheres", action="store_true",
                   help="also compare sphere sets (cuRobo's body model) that hold the capsules: rows, volume, step time")
    p.add_argument("--tool-length-m", type=float, default=0.0, metavar="M",
                   help="a tool's capsule along tool0's z to show with them [m] (the controller's tool_length_m)")
    p.add_argument("--tool-radius-m", type=float, default=0.0, metavar="M", help="its radius [m] (tool_radius_m)")
    p.set_defaults(func=cmd_body)


def cmd_ur_emulator(args: argparse.Namespace) -> int:
    """Run the UR controller emulator."""
    from fasm.ur_emulator.process import run

    return run(args)


def add_observer_bound(sub: Any) -> None:
    """`fasm observer-bound`."""
    p = sub.add_parser("observer-bound", help="print the GPIO error bound (rho, c1, c2, phi_0, r_d) as JSON",
                       description="Spectral radius of the GPIO error matrix Phi and the bound of the paper's eq. "
                       "(ineq) with W from (Phi/eta)^T W (Phi/eta) - W = -I. r_d = delta * phi_0 is printed in metres.")
    p.add_argument("--alpha", type=float, nargs="+", default=[5.0, 10.0, 2.0], metavar="A",
                   help="the observer's gains alpha_1..alpha_m")
    p.add_argument("--ts-s", type=float, default=0.04, metavar="S", help="sampling period [s]")
    p.add_argument("--eta", type=float, default=0.9999, help="decay bound, rho(Phi) < eta < 1")
    p.add_argument("--delta-cm", type=float, default=0.8, metavar="CM",
                   help="bound on the initial error ||E_0|| [cm, the paper's unit]")
    deprecated(p, "--ts", "--ts-s", "ts_s", type=float)
    deprecated(p, "--delta", "--delta-cm", "delta_cm", type=float)
    p.set_defaults(func=cmd_observer_bound)


def add_ur_emulator(sub: Any) -> None:
    """`fasm ur-emulator`, with the options of `python -m fasm.ur_emulator`."""
    from fasm.ur_emulator.process import add_emulator_args

    p = sub.add_parser("ur-emulator", help="a wire-level UR controller emulator (RTDE, dashboard, script) for tests",
                       description="Emulate a UR e-Series controller on a loopback address: RTDE on 30004, dashboard "
                       "on 29999, script on 30003, faults injected on a control port; it prints READY when every "
                       "port listens and serves until stopped.")
    add_emulator_args(p)
    p.set_defaults(func=cmd_ur_emulator)


def cmd_precompile(args: argparse.Namespace) -> int:
    """Compile the numba kernels into their cache."""
    from fasm.evaluation.precompile import precompile

    return 0 if precompile() else 1


def add_precompile(sub: Any) -> None:
    """`fasm precompile`."""
    p = sub.add_parser("precompile", help="compile the numba kernels into their on-disk cache (make venv and the image "
                       "run it)", description="Compile the controller's and the robot model's numba kernels into their "
                       "cache (__pycache__ beside the source, or NUMBA_CACHE_DIR) by running the paper's and the "
                       "recommended controller for a few steps (about 30 s of CPU the first time, 2 s after). Without "
                       "it the first run compiles them in every service that starts before a cache exists.")
    p.set_defaults(func=cmd_precompile)
