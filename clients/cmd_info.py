"""``sofastslam info``: summary of a log (config, counts, time span, landmarks seen)."""

from __future__ import annotations

import argparse
import json

import numpy as np

from service.mcaplog import read_log, sequence_from_log


def summarize(path: str) -> dict:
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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise an MCAP log")
    p.add_argument("log", help="MCAP log")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = summarize(args.log)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    cfg = s["config"] or {}
    print(f"log            {s['path']}")
    print(f"robot          {s['robot_id']}  (source: {cfg.get('source', '')}, seed: {cfg.get('seed')}, version: {cfg.get('software_version')})")
    print(f"motion model   {cfg.get('motion_model')}  control noise {cfg.get('control_noise')}")
    print(f"sensor         {cfg.get('sensor')}  ids: {s['observations_have_ids']}")
    print(f"controls       {s['controls']}")
    print(f"epochs         {s['observation_epochs']}  ({s['epochs_without_observations']} without observations)")
    print(f"observations   {s['observations']}")
    print(f"landmarks seen {s['landmarks_seen']}  (true map: {s['true_landmarks']})")
    print(f"truth poses    {s['truth_poses']}")
    print(f"duration       {s['duration_s']:.3f} s")
    for topic, n in sorted(s["topics"].items()):
        print(f"  {topic:<22} {n}")
    if s["recovered_unfinished_file"]:
        print("note: the file was not finished (writer stopped); read up to its last complete chunk")
    return 0
