"""``sofastslam import KIND ...``: real datasets to the project's MCAP log format.

- ``import mrclam DIR --robot N [--estimate-noise] -o out.mcap`` (UTIAS MRCLAM, one robot);
- ``import victoria DIR -o out.mcap`` (ACFR Victoria Park, RFS-SLAM's tree detections);
- ``import gtsam-graph FILE -o out.mcap`` (GTSAM ``load2D`` text).

The log is written to a temporary file and renamed, so a failed import leaves nothing behind.
A summary of what was read and skipped is printed (``--json`` for one JSON object).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from clients.importers import ImportResult, import_gtsam_graph, import_mrclam, import_victoria, write_result


def _floats(n: int, what: str, signed: bool = False):  # noqa: ANN202 - argparse type factory
    kind = "finite" if signed else "non-negative"

    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers ({what}), got {text!r}") from None
        bad = [v for v in vals if not (math.isfinite(v) if signed else v >= 0)]
        if len(vals) != n or bad:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated {kind} numbers ({what}), got {text!r}")
        return vals

    return parse


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two comma-separated landmark subjects A,B, got {text!r}") from None
    return a, b


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _nonnegative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return v


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", required=True, help="output MCAP log")
    p.add_argument("--sigma-range", type=_positive, default=None, help="range noise std, m (overrides the default)")
    p.add_argument("--sigma-bearing", type=_positive, default=None, help="bearing noise std, rad (overrides the default)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="import a real dataset (MRCLAM, Victoria Park, GTSAM graph) or a ROS 2 bag as an MCAP log")
    kinds = p.add_subparsers(dest="kind", metavar="KIND")
    kinds.required = True

    m = kinds.add_parser("mrclam", help="UTIAS MRCLAM: one robot, unicycle commands, barcoded landmarks with ids")
    m.add_argument("directory", help="folder with Barcodes.dat, Landmark_Groundtruth.dat, RobotN_*.dat")
    m.add_argument("--robot", type=int, required=True, choices=range(1, 6), metavar="N", help="robot 1-5")
    m.add_argument(
        "--estimate-noise", action="store_true",
        help="estimate sigma_range, sigma_bearing and the control noise from RobotN_Groundtruth.dat (required)",
    )
    m.add_argument("--control-noise", type=_floats(2, "v m/s, omega rad/s"), default=None, metavar="V,W", help="control noise std per control")
    m.add_argument(
        "--command-delay", type=_nonnegative, default=None, metavar="S",
        help="seconds between a velocity command's stamp and the robot's response (default: the importer's, see docs/real-data.md)",
    )
    m.add_argument(
        "--command-calibration", type=_floats(3, "speed scale, yaw-rate scale, yaw-rate bias rad/s", signed=True), default=None,
        metavar="A,B,C",
        help="v' = A v, omega' = B omega + C (default 1,1,0: as logged; Dataset 6's Vicon fit is "
        "0.924,0.947,-0.00228, docs/real-data.md)",
    )
    m.add_argument("--duration", type=_positive, default=None, help="keep only the first seconds of the run")
    m.add_argument(
        "--swap-truth", type=_pair, action="append", default=[], metavar="A,B",
        help="exchange the true positions of landmark subjects A and B (repeatable; Dataset 1: 11,17, see docs/results/real-data.md)",
    )
    _common(m)
    m.set_defaults(func=run_mrclam)

    v = kinds.add_parser("victoria", help="ACFR Victoria Park: ACFR vehicle model, tree detections without ids, GPS")
    v.add_argument("directory", help="the Victoria Park folder (with leung_rfs_slam/) or leung_rfs_slam/ itself")
    v.add_argument("--gps", choices=("valid", "all"), default="valid", help="GPS fixes to keep as truth (default: ACFR's valid ones)")
    v.add_argument("--align-s", type=_positive, default=30.0, help="seconds of GPS that place the run in the GPS frame (default 30)")
    v.add_argument("--control-noise", type=_floats(2, "speed m/s, steer rad"), default=None, metavar="V,G", help="control noise std per input")
    v.add_argument("--max-range", type=_positive, default=None, help="drop detections farther than this, m")
    v.add_argument("--duration", type=_positive, default=None, help="keep only the first seconds of the run")
    _common(v)
    v.set_defaults(func=run_victoria)

    g = kinds.add_parser("gtsam-graph", help="GTSAM load2D text: odometry controls, bearing-range observations with ids")
    g.add_argument("file", help="graph file (ODOMETRY/EDGE2, LANDMARK/BR, VERTEX2 lines)")
    g.add_argument("--dt", type=_positive, default=1.0, help="seconds between consecutive poses (the file has no time; default 1)")
    g.add_argument("--odometry-sigma", type=_floats(3, "dx m, dy m, dtheta rad"), default=None, metavar="DX,DY,DTH", help="control noise std (default: from the file)")
    _common(g)
    g.set_defaults(func=run_gtsam)

    from clients.import_rosbag2_args import add_rosbag2_parser  # argparse only; rosbags loads when it runs

    add_rosbag2_parser(kinds)


def _finish(result: ImportResult, args: argparse.Namespace, started: float) -> int:
    write_result(result, args.output)
    if args.json:
        print(
            json.dumps(
                {
                    "output": args.output,
                    "source": result.config.source,
                    "controls": result.sequence.n_controls,
                    "epochs": result.sequence.n_epochs,
                    "observations": result.sequence.n_observations,
                    "read": result.read,
                    "skipped": dict(result.skipped),
                    "notes": result.notes,
                    "seconds": round(time.perf_counter() - started, 3),
                },
                indent=2,
            )
        )
    else:
        print(f"wrote {args.output}")
        for line in result.summary_lines():
            print(f"  {line}")
        print(f"  took {time.perf_counter() - started:.2f} s")
    return 0


def run_mrclam(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    result = import_mrclam(
        args.directory,
        args.robot,
        estimate_noise_from_truth=args.estimate_noise,
        sigma_range_m=args.sigma_range,
        sigma_bearing_rad=args.sigma_bearing,
        control_noise=args.control_noise,
        duration_s=args.duration,
        swap_truth=tuple(args.swap_truth),
        command_delay_s=args.command_delay,
        command_calibration=tuple(args.command_calibration) if args.command_calibration else None,
    )
    return _finish(result, args, t0)


def run_victoria(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    result = import_victoria(
        args.directory,
        gps=args.gps,
        align_s=args.align_s,
        sigma_range_m=args.sigma_range,
        sigma_bearing_rad=args.sigma_bearing,
        control_noise=args.control_noise,
        max_range_m=args.max_range,
        duration_s=args.duration,
    )
    return _finish(result, args, t0)


def run_gtsam(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if Path(args.file).is_dir():  # the importer names a missing file itself
        raise ValueError(f"{args.file}: a folder; expected a GTSAM load2D text file")
    result = import_gtsam_graph(
        args.file,
        dt_s=args.dt,
        odometry_sigma=args.odometry_sigma,
        sigma_range_m=args.sigma_range,
        sigma_bearing_rad=args.sigma_bearing,
    )
    return _finish(result, args, t0)
