"""`fasm observer-bound` and `fasm ur-emulator`: the GPIO's error bound and the UR controller emulator."""

from __future__ import annotations

import argparse
import json
from typing import Any


def cmd_observer_bound(args: argparse.Namespace) -> int:
    """Print the GPIO error bound of the gains given as JSON."""
    from fasm.gpio_bound import GpioGains, gpio_bound

    bound = gpio_bound(GpioGains(tuple(args.alpha), args.ts, args.eta, args.delta))
    print(json.dumps({
        "alpha": list(args.alpha), "ts_s": args.ts, "eta": args.eta, "delta_cm": args.delta,
        "rho": bound.rho, "c1": bound.c1, "c2": bound.c2, "phi_0": bound.phi_0, "r_d": bound.r_d_m,
        "units": {"r_d": "m", "delta_cm": "cm", "ts_s": "s"},
    }, indent=2))
    return 0


def cmd_ur_emulator(args: argparse.Namespace) -> int:
    """Run the UR controller emulator with its own options."""
    from fasm.ur_emulator.process import main

    return main(args.emulator_args)


def add_observer_bound(sub: Any) -> None:
    """`fasm observer-bound`."""
    p = sub.add_parser("observer-bound", help="print the GPIO error bound (rho, c1, c2, phi_0, r_d) as JSON",
                       description="Spectral radius of the GPIO error matrix Phi and the bound of the paper's eq. "
                       "(ineq) with W from (Phi/eta)^T W (Phi/eta) - W = -I. r_d = delta * phi_0 is printed in metres.")
    p.add_argument("--alpha", type=float, nargs="+", default=[5.0, 10.0, 2.0], help="gains alpha_1..alpha_m")
    p.add_argument("--ts", type=float, default=0.04, help="sampling period [s]")
    p.add_argument("--eta", type=float, default=0.9999, help="decay bound, rho(Phi) < eta < 1")
    p.add_argument("--delta", type=float, default=0.8, help="bound on the initial error ||E_0|| [cm, the paper's unit]")
    p.set_defaults(func=cmd_observer_bound)


def add_ur_emulator(sub: Any) -> None:
    """`fasm ur-emulator` (its options are the emulator's own, --help included: `fasm.cli.main` hands them over)."""
    p = sub.add_parser("ur-emulator", help="a wire-level UR controller emulator (RTDE, dashboard, script) for tests",
                       description="Emulate a UR e-Series controller on a loopback address: RTDE on 30004, dashboard "
                       "on 29999, script on 30003, faults injected on a control port. `fasm ur-emulator --help` "
                       "after the subcommand lists its own options.", add_help=False)
    p.add_argument("emulator_args", nargs=argparse.REMAINDER, help="options of the emulator (e.g. --ip 127.0.0.2)")
    p.set_defaults(func=cmd_ur_emulator)
