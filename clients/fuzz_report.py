"""What ``sofastslam fuzz`` reports (``clients/cmd_fuzz.py`` runs the stream; split out of it): the
figures read back from the service's REST API (dead sessions, writer restarts, ingest accounting, the
valid robot's status), the valid robot's final map against an offline run of its messages, the targets
of issue 11 and the text output.

Standard library at module level (the command's start-up stays short, docs/cli.md); numpy and the
estimators are imported where the offline comparison runs.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "VALID_ROBOT", "TARGET_RSS_GROWTH_MB", "TARGET_P99_MS", "get_json", "flat_ingest", "figures",
    "compare_offline", "targets", "print_report",
]

VALID_ROBOT = "valid"
TARGET_RSS_GROWTH_MB = 200.0
TARGET_P99_MS = 50.0


def get_json(http: Any, path: str) -> tuple[int, Any]:
    """``(status code, JSON body or text)`` of ``GET path``; ``(0, repr(error))`` when it does not answer."""
    try:
        r = http.get(path)
    except Exception as exc:  # noqa: BLE001 - reported as not answering
        return 0, repr(exc)
    try:
        return r.status_code, r.json()
    except ValueError:
        return r.status_code, r.text[:200]


def flat_ingest(ingest: dict[str, Any]) -> dict[str, int]:
    """``GET /v1/ingest`` as flat counters (``rejected:<reason>``, ...): grouped or flat answers alike."""
    out: dict[str, int] = {}
    for key, value in ingest.items():
        if isinstance(value, dict):
            for reason, n in value.items():
                if isinstance(n, int):
                    out[f"{key}:{reason}" if key != "counters" else reason] = n
        elif isinstance(value, int) and not isinstance(value, bool):
            out[key] = value
    return out


def figures(http: Any, res: Any, ingest: dict[str, Any] | None, handled_before: int, cfg: Any,
             seq: Any) -> dict[str, Any]:
    """Dead sessions, writer restarts, the accounting and the valid robot's result, from the REST API."""
    out: dict[str, Any] = {"sent": res.sent, "sent_valid": res.sent_valid, "sent_hostile": res.sent_hostile,
                           "refused_by_zenoh": res.refused, "by_class": dict(res.by_class)}
    code, robots = get_json(http, "/v1/robots")
    if isinstance(robots, dict):
        robots = robots.get("robots")
    ids = [r["id"] for r in robots] if code == 200 and isinstance(robots, list) else []
    dead, live_received, statuses = [], 0, {}
    for rid in ids:
        code, st = get_json(http, f"/v1/robots/{rid}/status")
        ok = code == 200 and isinstance(st, dict) and not st.get("closed", True)
        if code == 200 and isinstance(st, dict):
            live_received += int(st.get("received", 0))
            statuses[rid] = st
        for part in ("map", "trajectory", "pose"):
            c, _ = get_json(http, f"/v1/robots/{rid}/{part}")
            ok = ok and (c == 200 or (part == "pose" and c == 404))
        if not ok:
            dead.append(rid)
    out["sessions"] = len(ids)
    out["dead_sessions"] = dead
    code, health = get_json(http, "/healthz")
    rec = health.get("recorder") if isinstance(health, dict) else None
    out["healthz"] = code
    out["writer_restarts"] = None if not isinstance(rec, dict) else rec.get("restarts")
    out["writer_alive"] = None if not isinstance(rec, dict) else rec.get("alive")
    out["writer_skipped_items"] = None if not isinstance(rec, dict) else rec.get("skipped_items")
    if ingest is not None:
        counters = {k: v for k, v in flat_ingest(ingest).items() if not k.startswith("accounting:")}
        total = counters.pop("received", -1)
        routed = counters.pop("routed", 0)
        counters.pop("admin_pending", None)  # not part of the identity (0 once idle)
        out["handled"] = total - handled_before  # the warm-up's messages excluded
        out["handled_total"] = total
        out["ingest_counters"] = counters
        out["routed"] = routed
        out["ingest_sum"] = routed + sum(int(v) for v in counters.values())
        out["live_sessions_received"] = live_received  # retired (restarted) sessions hold routed - this
        acc = ingest.get("accounting")  # LiveService.accounting(), when the API exposes it
        if isinstance(acc, dict) and "handled" in acc:
            out["accounting_identity"] = int(acc["handled"]) == sum(int(v) for k, v in acc.items() if k != "handled")
    else:
        out["handled"] = None
    st = statuses.get(VALID_ROBOT)
    out["valid_status"] = st
    out["valid"] = None if st is None else {
        "controls": [st.get("controls_processed"), seq.n_controls],
        "epochs": [st.get("observations_processed"), seq.n_epochs],
        "rejected": st.get("rejected"), "dropped": st.get("dropped"), "late": st.get("late"),
        "diverged": st.get("diverged"), "state": st.get("state"),
    }
    out["valid_pose_equal_offline"] = compare_offline(http, cfg, seq)
    return out


def compare_offline(http: Any, cfg: Any, seq: Any) -> dict[str, Any]:
    """The valid robot's final map (``GET .../map``: the full estimate's pose and landmarks, JSON
    floats round-trip exactly) against the offline run of its messages (``run_sequence``)."""
    import numpy as np

    from estimators.base import make_estimator
    from estimators.runner import run_sequence
    from service.session import filter_config_for

    est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
    final = run_sequence(est, seq, warmup=False).final
    code, m = get_json(http, f"/v1/robots/{VALID_ROBOT}/map")
    if code != 200 or not isinstance(m, dict):
        return {"equal": False, "why": f"GET map answered {code}"}
    live_pose = np.array([m["x"], m["y"], m["theta"]], dtype=np.float64)
    live_lm = {int(lm["id"]): (lm["x"], lm["y"]) for lm in m["landmarks"]}
    off_lm = {int(i): (float(p[0]), float(p[1])) for i, p in zip(final.landmark_ids, final.landmarks)}
    return {
        "equal": bool(np.array_equal(live_pose, final.pose)) and live_lm == off_lm,
        "max_abs_diff": float(np.max(np.abs(live_pose - final.pose))),
        "landmarks": [len(live_lm), len(off_lm)],
    }


def targets(res: dict[str, Any]) -> dict[str, bool]:
    """Each target of issue 11 (``clients/cmd_fuzz.py``) and whether ``res`` meets it."""
    rss = res["rss_mb"]["total"]
    p99 = res["rest"]["p99_ms"]
    return {
        "crashes 0": not res["crashed"],
        "dead sessions 0": not res["dead_sessions"],
        "writer restarts 0": res["writer_restarts"] in (0, None) and res["writer_alive"] is not False
        and len(res["writer_pids"]) <= 1,
        "sent == handled": res["handled"] == res["sent"] and res.get("ingest_sum") == res.get("handled_total")
        and res.get("accounting_identity", True),
        f"peak RSS growth < {TARGET_RSS_GROWTH_MB:.0f} MB": rss["peak"] - rss["before"] < TARGET_RSS_GROWTH_MB,
        f"REST read p99 < {TARGET_P99_MS:.0f} ms": p99 is not None and p99 < TARGET_P99_MS and not res["rest"]["errors"],
        "valid robot == offline": bool(res["valid_pose_equal_offline"].get("equal")) and not res["harmful_generated"],
        "valid robot's counters == what was aimed at it": res["valid_counters_differ"] == {},
    }


def print_report(res: dict[str, Any]) -> None:
    """The figures of ``res`` as text, units in every line, then each target met or MISSED."""
    rss, rest, v = res["rss_mb"], res["rest"], res["valid"]
    print(f"sofastslam fuzz: {res['sent_hostile']} hostile messages (seed {res['seed']}, {res['robots']} other robots) "
          f"beside robot {VALID_ROBOT!r} ({res['sent_valid']} messages) against `serve` (pid {res['service_pid']}), "
          f"streamed in {res['stream_wall_s']:.1f} s")
    print(f"  crashes (service exited during the run): {int(res['crashed'])}; exit code at SIGTERM: "
          f"{res['service_exit_code']}")
    print(f"  dead sessions (closed or not answering): {len(res['dead_sessions'])} of {res['sessions']}"
          + (f" {res['dead_sessions']}" if res["dead_sessions"] else ""))
    if "writer_killed" in res:
        print(f"  (--kill-writer-at: this command SIGKILLed the service's writer, pid {res['writer_killed']})")
    if res["writer_restarts"] is None:
        print(f"  writer restarts: {len(res['writer_pids']) - 1} (writer pids seen in /proc: {res['writer_pids']}; "
              "/healthz reports no recorder state)")
    else:
        print(f"  writer restarts: {res['writer_restarts']} (/healthz: alive {res['writer_alive']}, items skipped "
              f"{res['writer_skipped_items']}; writer pids seen in /proc {res['writer_pids']})")
    eq = "equal" if res["handled"] == res["sent"] else "NOT equal"
    print(f"  sent {res['sent']} (+{res['refused_by_zenoh']} refused by zenoh itself), handled by ingest "
          f"{res['handled']}: {eq}")
    if res.get("ingest_counters") is not None:
        parts = ", ".join(f"{k} {v}" for k, v in sorted(res["ingest_counters"].items()) if v)
        print(f"    breakdown of all {res['handled_total']} handled (warm-up included): routed to sessions "
              f"{res['routed']} + {parts} = {res['ingest_sum']}; received by live sessions "
              f"{res['live_sessions_received']} (the rest by restarted ones)")
    if "accounting_identity" in res:
        print(f"    GET /v1/ingest accounting: handled == sum of its breakdown: {res['accounting_identity']}")
    for k in ("total", "service", "writer"):
        r = rss[k]
        print(f"  RSS {k}: before {r['before']:.0f} MB, peak {r['peak']:.0f} MB (+{r['peak'] - r['before']:.0f}), "
              f"after {r['after']:.0f} MB")
    if rest["reads"]:
        print(f"  REST reads during the run (GET /v1/robots and /v1/robots/{VALID_ROBOT}/status): {rest['reads']}, "
              f"p50 {rest['p50_ms']:.1f} ms, p99 {rest['p99_ms']:.1f} ms, max {rest['max_ms']:.1f} ms; "
              f"errors {rest['errors'] or 0}")
    if v is not None:
        cmp_ = res["valid_pose_equal_offline"]
        print(f"  valid robot: controls {v['controls'][0]}/{v['controls'][1]}, epochs {v['epochs'][0]}/{v['epochs'][1]}, "
              f"state {v['state']}, diverged {v['diverged']}; final map (pose and landmarks) equal to the "
              f"offline run: {'yes' if cmp_.get('equal') else 'NO'} (pose max |diff| {cmp_.get('max_abs_diff')}, "
              f"landmarks live/offline {cmp_.get('landmarks')})")
        print(f"    its rejected {v['rejected']}, dropped {v['dropped']}, late {v['late']}")
        diff = res["valid_counters_differ"]
        print("    each of its counters equals what was aimed at it (clients/hostile_expect.py): "
              + ("yes" if diff == {} else f"NO: expected/got {diff}"))
    print("  sent by class: " + ", ".join(f"{k} {n}" for k, n in sorted(res["by_class"].items())))
    for name, ok in res["targets"].items():
        print(f"  target {name}: {'met' if ok else 'MISSED'}")
