"""`fasm observer-bound` and `fasm ur-emulator`: the GPIO's error bound and the UR controller emulator."""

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
