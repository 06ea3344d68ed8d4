"""``hilcan identify``: identification from a trace (Salcudean et al. §5.1–5.2).

- ``position``: the pole a of the closed position loop P(s) = a/(s + a) (eq 35) by least
  squares from the reference l_d and the measured extension l of a tracking run.
- ``environment``: K_e and B_e of f = K_e (l - l_c) + B_e dl/dt (eq 37) by least squares
  from extension and load-pin force in contact.

Both read the signals a real machine's trace has too: by default the StickSensors frames
(``/can/decoded/StickSensors``: Extension, LoadPinForce), which ``hilcan record`` writes
from a live bus just as a simulated run does; l_d comes from the controller's trace
(``/controller/internals``). ``--source truth`` uses the plant FMU's ground truth instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from hilcan.errors import ConfigError

SENSOR_TOPIC = "/can/decoded/StickSensors"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "identify",
        help="identify the position-loop pole or the environment from a trace",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    verbs = p.add_subparsers(dest="identify_command", metavar="WHAT", required=True)

    pos = verbs.add_parser("position", help="pole a of P(s) = a/(s+a) from a tracking run")
    pos.add_argument("trace", type=Path)
    pos.add_argument(
        "--reference",
        default="/controller/internals:l_d_m",
        metavar="TOPIC:FIELD",
        help="reference l_d (default /controller/internals:l_d_m)",
    )
    pos.add_argument(
        "--response",
        default="/controller/internals:l_m",
        metavar="TOPIC:FIELD",
        help="measured l at the reference's sample times (default /controller/internals:l_m)",
    )
    pos.add_argument("--json", action="store_true")

    env = verbs.add_parser("environment", help="K_e and B_e from contact data")
    env.add_argument("trace", type=Path)
    env.add_argument(
        "--source",
        choices=["sensors", "truth"],
        default="sensors",
        help="sensors: StickSensors frames (as on a real machine; default); truth: plant FMU",
    )
    env.add_argument(
        "--min-force",
        type=float,
        default=50.0,
        metavar="N",
        help="contact where the load-pin force exceeds this (sensors), N (default 50)",
    )
    env.add_argument(
        "--contact-point",
        type=float,
        metavar="M",
        help="known contact extension l_c, m (default: fitted too)",
    )
    env.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    from hilcan.commands.trace import open_trace

    reader = open_trace(args.trace)
    result = (
        identify_position(reader, args.reference, args.response)
        if args.identify_command == "position"
        else identify_environment(reader, args.source, args.min_force, args.contact_point)
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
            print(f"{key}: {text}")
    return 0


def identify_position(reader: Any, reference: str, response: str) -> dict[str, Any]:
    """The pole a (1/s) with the fit of the first-order model to the response."""
    from can_bridge.trace.plots import Signal
    from controller.identify import first_order_pole

    ref, resp = Signal.parse(reference), Signal.parse(response)
    t, l_d = reader.series(ref.topic, ref.field)
    t2, l = reader.series(resp.topic, resp.field)
    if not np.array_equal(t, t2):
        l = np.interp(t, t2, l)
    keep = np.append(np.diff(t) > 0, True) & np.isfinite(l_d) & np.isfinite(l)
    t, l_d, l = t[keep], l_d[keep], l[keep]
    if t.size < 3:
        raise ConfigError(f"{reader.path}: fewer than 3 samples of {ref} and {resp}")
    dt = float(np.median(np.diff(t)))
    a = first_order_pole(l_d, l, dt)
    alpha = 1.0 - np.exp(-a * dt)
    model = np.empty_like(l)
    model[0] = l[0]
    for k in range(1, l.size):  # l[k+1] = (1 - alpha) l[k] + alpha l_d[k]
        model[k] = (1.0 - alpha) * model[k - 1] + alpha * l_d[k - 1]
    fit = 1.0 - float(np.linalg.norm(l - model) / np.linalg.norm(l - l.mean()))
    return {
        "a_per_s": a,
        "time_constant_s": 1.0 / a,
        "fit": fit,
        "samples": int(t.size),
        "dt_s": dt,
        "reference": str(ref),
        "response": str(resp),
    }


def identify_environment(
    reader: Any, source: str, min_force_n: float, contact_point_m: float | None
) -> dict[str, Any]:
    """K_e (N/m), B_e (N s/m) and the contact point from contact samples."""
    from can_bridge.trace import TRUTH_TOPIC
    from controller.identify import environment

    if source == "truth":
        t, l = reader.series(TRUTH_TOPIC, "extension_m")
        _, f = reader.series(TRUTH_TOPIC, "load_pin_force_N")
        _, contact = reader.series(TRUTH_TOPIC, "contact")
        est = environment(t, l, f, contact > 0.5, l_contact_m=contact_point_m)
        where = f"{TRUTH_TOPIC} (contact flag)"
    else:
        t, l = reader.series(SENSOR_TOPIC, "Extension")
        _, f = reader.series(SENSOR_TOPIC, "LoadPinForce")
        est = environment(t, l, f, min_force_n=min_force_n, l_contact_m=contact_point_m)
        where = f"{SENSOR_TOPIC} (contact: LoadPinForce > {min_force_n:g} N)"
    return {
        "K_e_N_per_m": est.k_e_n_per_m,
        "B_e_Ns_per_m": est.b_e_n_s_per_m,
        "contact_point_m": est.l_contact_m,
        "rms_residual_N": est.rms_residual_n,
        "samples": est.samples,
        "source": where,
    }
