"""``sofastslam info``: summary of a log (config, counts, time span, landmarks seen).

Human output (docs/cli.md): the config's models with named components and units (angles in
degrees), counts per topic; ``--json`` prints :func:`summarize` (the config as the log stores it,
in SI units: radians).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from clients.format import degrees, fields, metres, num, seconds, stamp_s, table

__all__ = ["register", "run", "summarize", "info_lines"]

#: the components of each motion model's control u: (name, unit, given in radians)
CONTROL_COMPONENTS: dict[str, list[tuple[str, str, bool]]] = {
    "bicycle": [("speed", "m/s", False), ("steer", "deg", True)],
    "unicycle": [("speed", "m/s", False), ("turn rate", "deg/s", True)],
    "odometry": [("dx", "m", False), ("dy", "m", False), ("dtheta", "deg", True)],
    "acfr": [("speed", "m/s", False), ("steer", "deg", True)],
}


def summarize(path: str) -> dict:
    """The log's counts, time span and config (as stored: SI units, radians)."""
    import numpy as np

    from service.mcaplog import read_log, sequence_from_log

    lg = read_log(path)
    seq = sequence_from_log(lg)
    ids = seq.obs_true_ids if seq.obs_true_ids is not None else seq.obs_ids
    seen = sorted(set(int(i) for i in ids.tolist() if i >= 0))
    cfg = lg.config
    return {
        "path": str(path),
        "robot_id": seq.robot_id,
        "controls": seq.n_controls,
        "observation_epochs": seq.n_epochs,
        "observations": seq.n_observations,
        "truth_poses": 0 if seq.truth_stamps_ns is None else int(seq.truth_stamps_ns.shape[0]),
        "true_landmarks": 0 if seq.true_landmarks is None else int(seq.true_landmarks.shape[0]),
        "duration_s": round(seq.duration_s(), 9),
        "landmarks_seen": len(seen) if seen else None,
        "observations_have_ids": seq.has_ids,
        "epochs_without_observations": int(np.sum(np.diff(seq.obs_offsets) == 0)),
        "topics": lg.topic_counts,
        "recovered_unfinished_file": lg.recovered,
        "config": json.loads(cfg.model_dump_json()) if cfg else None,
    }


def _motion(model: dict[str, Any]) -> str:
    name = model.get("name", "?")
    params = [f"{k.removesuffix('_m').replace('_', ' ')} {metres(v, trim=True)} m" for k, v in model.items() if k.endswith("_m")]
    return name + (f" ({', '.join(params)})" if params else "")


def _control_noise(model_name: str, noise: list[float]) -> str:
    comps = CONTROL_COMPONENTS.get(model_name)
    if comps is None or len(comps) != len(noise):
        return ", ".join(num(v, trim=True) for v in noise) + " (in the control's units)"
    return ", ".join(
        f"{name} {degrees(v, trim=True) if rad else num(v, trim=True)} {unit}" for (name, unit, rad), v in zip(comps, noise)
    )


def _sensor(s: dict[str, Any]) -> str:
    return (
        f"range sigma {metres(s.get('sigma_range_m'), trim=True)} m, "
        f"bearing sigma {degrees(s.get('sigma_bearing_rad'), trim=True)} deg, "
        f"max range {metres(s.get('max_range_m'), trim=True)} m, field of view {degrees(s.get('fov_rad'), trim=True)} deg"
    )


def info_lines(s: dict[str, Any]) -> list[str]:
    """The human summary of :func:`summarize`'s dictionary."""
    cfg = s["config"] or {}
    pairs: list[tuple[str, object]] = [("log", s["path"]), ("robot", s["robot_id"])]
    if cfg:
        seed = "drawn by the service" if cfg.get("seed") is None else cfg.get("seed")
        model = cfg.get("motion_model") or {}
        x0, y0, th0 = cfg.get("initial_pose") or (0.0, 0.0, 0.0)
        limits = cfg.get("limits") or {}
        pairs += [
            ("source", f"{cfg.get('source') or '-'} (software {cfg.get('software_version')}, seed {seed})"),
            ("estimator", f"{cfg.get('estimator')}, {cfg.get('particles')} particles (as configured for the live session)"),
            ("motion model", _motion(model)),
            ("control noise", f"1-sigma {_control_noise(model.get('name', ''), cfg.get('control_noise') or [])}"),
            ("sensor", _sensor(cfg.get("sensor") or {})),
            ("start", f"stamp {stamp_s(cfg.get('start_stamp_ns'))} s, pose x {metres(x0, trim=True)} m, "
                      f"y {metres(y0, trim=True)} m, heading {degrees(th0, trim=True)} deg"),
            ("input limits", f"|control| <= {num(limits.get('max_abs_control'), trim=True)} (each component, in its SI unit), "
                             f"range <= {metres(limits.get('max_range_m'), trim=True)} m"),
        ]
    else:
        pairs.append(("config", "none in the log (defaults apply)"))
    pairs += [
        ("landmark ids", "in the observations" if s["observations_have_ids"] else "none (data association by the estimator)"),
        ("controls", s["controls"]),
        ("epochs", f"{s['observation_epochs']} ({s['epochs_without_observations']} without observations)"),
        ("observations", s["observations"]),
        ("landmarks seen", f"{s['landmarks_seen'] if s['landmarks_seen'] is not None else '-'} "
                           f"(true map: {s['true_landmarks']})"),
        ("truth poses", s["truth_poses"]),
        ("duration", f"{seconds(s['duration_s'])} s"),
    ]
    lines = fields(pairs)
    lines += ["", *table(["topic", "messages"], sorted(s["topics"].items()))]
    if s["recovered_unfinished_file"]:
        lines.append("note: the file was not finished (writer stopped); read up to its last complete chunk")
    return lines


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise an MCAP log")
    p.add_argument("log", help="MCAP log")
    p.add_argument("--json", action="store_true", help="print one JSON object (config as stored: SI units, radians)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = summarize(args.log)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print("\n".join(info_lines(s)))
    return 0
