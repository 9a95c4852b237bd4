"""``sofastslam simulate``: the paper's test bed (Bailey's simulator) as an MCAP log."""

from __future__ import annotations

import argparse
import json
import math
import sys

from clients.simulator import SimConfig, load_map, simulate
from service.mcaplog import write_sequence


def add_simulation_arguments(p: argparse.ArgumentParser) -> None:
    """The simulator's flags, every default of Bailey's configfile.m (shared by other commands)."""
    d = SimConfig()
    g = p.add_argument_group("scenario (defaults: Bailey's FastSLAM simulator)")
    g.add_argument("--map", default=None, help="map JSON with 'landmarks' and 'waypoints' (default: the paper's webmap)")
    g.add_argument("--loops", type=int, default=d.loops, help="loops through the waypoints (default %(default)s)")
    g.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    g.add_argument("--sigma-v", type=float, default=d.sigma_v_mps, help="control noise on speed, m/s (default %(default)s)")
    g.add_argument("--sigma-g", type=float, default=None, help="control noise on steer, degrees (default %g)" % math.degrees(d.sigma_g_rad))
    g.add_argument("--sigma-r", type=float, default=d.sigma_r_m, help="range noise, m (default %(default)s)")
    g.add_argument("--sigma-b", type=float, default=None, help="bearing noise, degrees (default %g)" % math.degrees(d.sigma_b_rad))
    g.add_argument("--speed", type=float, default=d.speed_mps, help="vehicle speed V, m/s (default %(default)s)")
    g.add_argument("--max-steer", type=float, default=None, help="max steer MAXG, degrees (default %g)" % math.degrees(d.max_steer_rad))
    g.add_argument("--rate-steer", type=float, default=None, help="max steer rate RATEG, degrees/s (default %g)" % math.degrees(d.rate_steer_radps))
    g.add_argument("--wheelbase", type=float, default=d.wheelbase_m, help="wheelbase, m (default %(default)s)")
    g.add_argument("--dt-controls", type=float, default=d.dt_controls_s, help="control period, s (default %(default)s)")
    g.add_argument("--dt-observe", type=float, default=d.dt_observe_s, help="observation period, s (default %(default)s; literal dtsum timing)")
    g.add_argument("--max-range", type=float, default=d.max_range_m, help="sensor max range, m (default %(default)s)")
    g.add_argument("--fov", type=float, default=None, help="sensor field of view, degrees (default %g)" % math.degrees(d.fov_rad))
    g.add_argument("--at-waypoint", type=float, default=d.at_waypoint_m, help="waypoint reached within, m (default %(default)s)")
    g.add_argument("--no-ids", action="store_true", help="leave landmark ids out of the observations (truth keeps them)")
    g.add_argument("--robot", default=d.robot_id, help="robot id (default %(default)s)")


def _radians_or_default(value_deg: float | None, default_rad: float) -> float:
    """Degrees from a flag to radians; an absent flag keeps the exact default (no round trip)."""
    return default_rad if value_deg is None else math.radians(value_deg)


def sim_config_from_args(args: argparse.Namespace) -> SimConfig:
    d = SimConfig()
    for name in ("loops", "speed", "wheelbase", "dt_controls", "dt_observe", "max_range", "fov", "at_waypoint"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("sigma_v", "sigma_g", "sigma_r", "sigma_b"):
        if getattr(args, name) is not None and getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.sigma_r == 0 or args.sigma_b == 0:  # None (default) is fine
        raise ValueError("--sigma-r and --sigma-b must be > 0 (a zero-noise sensor has no likelihood)")
    return SimConfig(
        speed_mps=args.speed,
        max_steer_rad=_radians_or_default(args.max_steer, d.max_steer_rad),
        rate_steer_radps=_radians_or_default(args.rate_steer, d.rate_steer_radps),
        wheelbase_m=args.wheelbase,
        dt_controls_s=args.dt_controls,
        dt_observe_s=args.dt_observe,
        sigma_v_mps=args.sigma_v,
        sigma_g_rad=_radians_or_default(args.sigma_g, d.sigma_g_rad),
        sigma_r_m=args.sigma_r,
        sigma_b_rad=_radians_or_default(args.sigma_b, d.sigma_b_rad),
        max_range_m=args.max_range,
        fov_rad=_radians_or_default(None if args.fov is None else min(args.fov, 360.0), d.fov_rad),
        at_waypoint_m=args.at_waypoint,
        loops=args.loops,
        seed=args.seed,
        ids=not args.no_ids,
        robot_id=args.robot,
        world=load_map(args.map) if args.map else None,
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate the paper's world and write an MCAP log")
    add_simulation_arguments(p)
    p.add_argument("-o", "--output", help="output MCAP path")
    p.add_argument("--json", action="store_true", help="print a JSON summary (file, counts, publication) on stdout")
    p.add_argument("--publish", action="store_true",
                   help="stream the simulated run over Zenoh to a service (config first) instead of or besides -o")
    from clients.publish import add_publish_arguments

    add_publish_arguments(p, robot=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = sim_config_from_args(args)
    if not args.output and not args.publish:
        raise ValueError("-o/--output or --publish is required: expected a path for the MCAP log or a service to stream to")
    run_config, seq = simulate(cfg)
    summary: dict[str, object] = {}
    if args.publish:
        from clients.publish import open_client_session, publish_messages, security_from_args
        from service.mcaplog import messages_from_sequence

        with open_client_session(
            args.zenoh_connect, config_file=args.zenoh_config, overrides=args.cfg, security=security_from_args(args)
        ) as zs:
            res = publish_messages(
                zs, messages_from_sequence(run_config, seq), robot_id=args.robot, rate=args.rate,
                wait_timeout=args.wait_timeout, batch=args.batch,
            )
        st = res.status
        summary["published"] = {
            "robot_id": res.robot_id, "messages": res.sent_data, "wall_s": res.wall_s,
            "controls_processed": None if st is None else st.controls_processed,
            "observations_processed": None if st is None else st.observations_processed,
        }
        if not args.json:
            print(
                f"published {res.sent_data} messages as robot {res.robot_id} in {res.wall_s:.2f} s"
                + (f"; service processed {st.controls_processed} controls, {st.observations_processed} epochs" if st else ""),
                file=sys.stderr,
            )
        if not args.output:
            if args.json:
                print(json.dumps(summary, indent=2))
            return 0
    write_sequence(args.output, run_config, seq)
    if args.json:
        summary.update(output=str(args.output), controls=seq.n_controls, epochs=seq.n_epochs,
                       observations=seq.n_observations, landmarks_seen=len(set(seq.obs_true_ids.tolist())),
                       duration_s=seq.duration_s())
        print(json.dumps(summary, indent=2))
        return 0
    print(
        f"wrote {args.output}: {seq.n_controls} controls, {seq.n_epochs} observation epochs, "
        f"{seq.n_observations} observations of {len(set(seq.obs_true_ids.tolist()))} landmarks, "
        f"{seq.duration_s():.2f} s",
        file=sys.stderr,
    )
    return 0
