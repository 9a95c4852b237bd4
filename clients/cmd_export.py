"""``sofastslam export``: write a trajectory of a log (truth, filter or smoother) as a TUM file."""

from __future__ import annotations

import argparse

import numpy as np

from estimators.base import estimator_names

WHICH = ("truth", "filter", "smoother", "causal", "dead-reckoning")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a trajectory as a TUM file (t x y z qx qy qz qw) for evo and other tools",
        description="truth: the log's ground truth (a NaN heading is written as 0); filter: the estimator's "
        "weighted mean after every control; smoother: the GTSAM batch smoother at every control stamp; "
        "causal: the iSAM2 estimate of each keyframe right after its data; dead-reckoning: the controls integrated.",
    )
    p.add_argument("log", help="MCAP log")
    p.add_argument("--tum", required=True, metavar="FILE", help="output TUM trajectory file")
    p.add_argument("--which", default="smoother", choices=WHICH, help="which trajectory (default smoother)")
    p.add_argument("--estimator", default="sofastslam", choices=estimator_names(), help="for --which filter (and smoother on a log without ids)")
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def trajectory(seq, which: str, estimator: str, particles: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps_ns, poses_xyt)`` of the chosen trajectory."""
    from reference.smoother import causal_reference, smooth
    from service.scoring import filter_association, run_filter

    if which == "truth":
        if seq.truth_stamps_ns is None or seq.truth_poses is None:
            raise ValueError("the log has no ground truth (/truth channel); choose --which filter or smoother")
        return seq.truth_stamps_ns, seq.truth_poses
    if which == "dead-reckoning":
        from reference.keyframes import control_increments, dead_reckoning

        return seq.control_stamps_ns, dead_reckoning(seq.initial_pose, control_increments(seq))[1:]
    if which == "filter":
        return seq.control_stamps_ns, run_filter(seq, estimator, particles, seed).mean_poses
    association = None if seq.has_ids else filter_association(seq, run_filter(seq, estimator, particles, seed))
    if which == "smoother":
        return seq.control_stamps_ns, smooth(seq, association=association).control_poses[1:]
    res = causal_reference(seq, association=association, pose_covs=False)
    return res.keyframe_stamps_ns, res.poses


def run(args: argparse.Namespace) -> int:
    from reference.tum import write_tum
    from service.mcaplog import read_sequence

    seq = read_sequence(args.log)
    stamps, poses = trajectory(seq, args.which, args.estimator, args.particles, args.seed)
    write_tum(args.tum, stamps, poses)
    print(f"wrote {len(stamps)} poses ({args.which}) to {args.tum}")
    return 0
