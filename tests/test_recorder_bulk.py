"""The bulk recorder items (service/recorder_bulk.py; docs/recording.md, "IPC items").

A ``run`` item writes exactly the records of the ``upd`` items of its updates (the input, the
``/slam/estimate`` JSON of service/session_pose.py, the Foxglove pose where asked), and an
``ins`` item those of its ``in`` items; a malformed bulk item is skipped whole with its reason
and nothing of it is written.
"""

from __future__ import annotations

from mcap.reader import make_reader

from service.messages import Control, GroundTruth, PoseEstimate, RunConfig, parse
from service.recorder import RecorderHost
from service.session_pose import pose_head, pose_json, pose_json_run


def _records(path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _s, ch, m in make_reader(f).iter_messages()]


def _run_args(n: int, base: int = 0):
    stamps = [base + 25_000_000 * (k + 1) for k in range(n)]
    seqs = list(range(base, base + n))
    raws = [Control(stamp_ns=s, seq=q, u=[1.0, 0.01 * q]).to_json() for s, q in zip(stamps, seqs)]
    xs, ys, ths = [0.1 * k for k in range(n)], [-0.2 * k for k in range(n)], [0.003 * k for k in range(n)]
    states = ["tracking"] * (n - 2) + ["degraded"] * 2
    fox = [k % 2 == 0 for k in range(n)]
    return stamps, seqs, raws, xs, ys, ths, states, fox


def test_a_run_item_writes_the_records_of_its_updates_and_an_ins_item_those_of_its_inputs(tmp_path):
    head = pose_head("rb")
    stamps, seqs, raws, xs, ys, ths, states, fox = _run_args(6)
    cov, cov_stamp = "[0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.0]", "0"
    truth = [GroundTruth(stamp_ns=s, seq=k, x=1.0, y=2.0) for k, s in enumerate(stamps)]
    host = RecorderHost()
    try:
        bulk, single = host.open(tmp_path / "bulk.mcap"), host.open(tmp_path / "single.mcap")
        for rec in (bulk, single):
            rec.write_input(RunConfig(robot_id="rb", seed=1))
        bulk.write_inputs_raw("/truth", stamps, [t.to_json() for t in truth])
        bulk.write_run("/control", stamps, raws, head, "control", seqs, xs, ys, ths, 11, 3, 1, 2, cov, cov_stamp,
                       states, fox)
        prebuilt = pose_json_run(head, "control", stamps, seqs, xs, ys, ths, 17, 9, 1, 2, cov, cov_stamp, states)
        bulk.write_run("/control", stamps, raws, head, "control", seqs, xs, ys, ths, 17, 9, 1, 2, cov, cov_stamp,
                       states, fox, prebuilt)
        for t in truth:
            single.write_input(t)
        for ui0, c0 in ((11, 3), (17, 9)):
            for k in range(6):
                data = pose_json(head, stamps[k], ui0 + k, "control", seqs[k], xs[k], ys[k], ths[k], cov, cov_stamp,
                                 states[k], c0 + k, 2)
                single.write_update("/control", stamps[k], raws[k], data, xs[k], ys[k], ths[k], fox[k])
        bulk.close()
        single.close()
    finally:
        host.close()
    a, b = _records(tmp_path / "bulk.mcap"), _records(tmp_path / "single.mcap")
    assert a == b
    est = [parse(PoseEstimate, d) for t, _s, d in a if t == "/slam/estimate"]
    est.sort(key=lambda e: e.update_index)
    assert [e.update_index for e in est] == list(range(11, 23))
    assert [e.state for e in est[:6]] == states and est[5].controls_processed == 8
    assert sum(t == "/slam/pose" for t, _s, _d in a) == 2 * sum(fox)


def test_a_malformed_bulk_item_is_skipped_whole_with_its_reason(tmp_path):
    from collections import Counter

    head = pose_head("rb")
    stamps, seqs, raws, xs, ys, ths, states, fox = _run_args(3)
    good = ("run", "/control", stamps, raws, head, "control", seqs, xs, ys, ths, 1, 1, 1, 0, "null", "null", states,
            fox, None)

    def bad(k: int, v):
        return good[:k] + (v,) + good[k + 1:]

    hostile = [
        (good[:-1], "bad_item"),
        (bad(1, "/nope"), "unknown_topic"),
        (bad(2, [1, -5, 3]), "bad_stamp"),
        (bad(2, stamps[:2]), "bad_payload"),
        (bad(3, [b"{}", "str", b"{}"]), "bad_payload"),
        (bad(10, 1.5), "bad_item"),
        (bad(16, ["tracking", 3, "lost"]), "bad_item"),
        (bad(18, [b"{}"]), "bad_payload"),
        (("ins", "/truth", [1, 2], [b"{}"]), "bad_payload"),
        (("ins", "/truth", [2**64], [b"{}"]), "bad_stamp"),
        (("ins", "/slam/map", [1], [b"{}"]), "unknown_topic"),
        (("ins", "/truth"), "bad_item"),
        (bad(7, [float("nan"), 0.0, 0.0]), "nonfinite_pose"),  # the estimates kept, that Foxglove pose left out
    ]
    host = RecorderHost()
    try:
        rec = host.open(tmp_path / "bad.mcap")
        rec.write_input(RunConfig(robot_id="rb", seed=1))
        for item, _reason in hostile:
            rec._put(item)
        stats = host.stats()
        assert stats["files"][rec._rid]["skip_reasons"] == dict(Counter(r for _i, r in hostile))
        rec.close()
    finally:
        host.close()
    counts = Counter(t for t, _s, _d in _records(tmp_path / "bad.mcap"))
    assert counts["/slam/estimate"] == 3 and counts["/control"] == 3 and counts["/slam/pose"] == sum(fox) - 1
    assert "/truth" not in counts


def test_the_checks_at_once_refuse_what_the_one_by_one_checks_refused(tmp_path):
    """The bulk checks (one set of the types, min/max, a sum for finiteness) skip exactly what the checks
    element by element skipped: bools and numpy ints as stamps, a str estimate, and a Foxglove pose whose
    number is a bool, an int beyond the float range or infinite (only that pose left out)."""
    import numpy as np
    from collections import Counter

    head = pose_head("rb")
    stamps, seqs, raws, xs, ys, ths, states, fox = _run_args(3)
    good = ("run", "/control", stamps, raws, head, "control", seqs, xs, ys, ths, 1, 1, 1, 0, "null", "null", states,
            fox, None)

    def bad(k: int, v):
        return good[:k] + (v,) + good[k + 1:]

    hostile = [
        (bad(2, [True, stamps[1], stamps[2]]), "bad_stamp"),
        (bad(2, [np.int64(s) for s in stamps]), "bad_stamp"),
        (bad(6, [1, False, 3]), "bad_item"),
        (bad(18, [b"{}", "{}", b"{}"]), "bad_payload"),
        (bad(7, [True, 0.0, 0.0]), "nonfinite_pose"),
        (bad(8, [10**400, 0.0, 0.0]), "nonfinite_pose"),
        (bad(9, [0.0, 0.0, -float("inf")]), "nonfinite_pose"),
        (bad(7, [1e308, 0.0, 1e308]), None),  # finite, though their sum is not: both poses written
    ]
    host = RecorderHost()
    try:
        rec = host.open(tmp_path / "bad.mcap")
        rec.write_input(RunConfig(robot_id="rb", seed=1))
        for item, _reason in hostile:
            rec._put(item)
        stats = host.stats()
        assert stats["files"][rec._rid]["skip_reasons"] == dict(Counter(r for _i, r in hostile if r is not None))
        rec.close()
    finally:
        host.close()
    counts = Counter(t for t, _s, _d in _records(tmp_path / "bad.mcap"))
    assert counts["/slam/estimate"] == 3 * 4 and counts["/control"] == 3 * 4
    assert counts["/slam/pose"] == 3 * (sum(fox) - 1) + sum(fox)


def test_every_foxglove_pose_pattern_writes_the_records_of_single_updates(tmp_path):
    """No pose asked for, every one, some, and every one asked for but not finite (estimates kept, poses left
    out, ``nonfinite_pose``): the run item's records are those of its single updates, in the writer process
    (its fast paths) and in this one (the library's add_message), byte for byte the same file here."""
    from service.recorder_file import RecordingFile

    head = pose_head("rb")
    cov, cov_stamp = "[0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.0]", "0"
    n = 5
    patterns = {"none": ([False] * n, None), "all": ([True] * n, None), "some": ([True, False, False, True, True], None),
                "nonfinite": ([True] * n, float("nan"))}
    cfg = RunConfig(robot_id="rb", seed=1)
    host = RecorderHost()
    try:
        for name, (fox, bad_x) in patterns.items():
            stamps, seqs, raws, xs, ys, ths, states, _fox = _run_args(n, base=100)
            if bad_x is not None:
                xs = [bad_x] * n
            run = ("run", "/control", stamps, raws, head, "control", seqs, xs, ys, ths, 4, 2, 1, 1, cov, cov_stamp,
                   states, fox, None)
            singles = [("upd", "/control", stamps[k], raws[k],
                        pose_json(head, stamps[k], 4 + k, "control", seqs[k], xs[k], ys[k], ths[k], cov, cov_stamp,
                                  states[k], 2 + k, 1), xs[k], ys[k], ths[k], fox[k]) for k in range(n)]
            bulk, single = host.open(tmp_path / f"{name}-bulk.mcap"), host.open(tmp_path / f"{name}-single.mcap")
            for rec, items in ((bulk, [run]), (single, singles)):
                rec.write_input(cfg)
                for it in items:
                    rec._put(it)
            bulk.close()
            single.close()
            files = []
            for kind, items in (("bulk", [run]), ("single", singles)):  # in this process
                f = RecordingFile(str(tmp_path / f"{name}-{kind}-here.mcap"), 1.0, 256 * 1024)
                f.write(("config", cfg.to_json()))
                reasons = [f.write(it) for it in items]
                f.close()
                files.append((tmp_path / f"{name}-{kind}-here.mcap").read_bytes())
                assert set(reasons) == ({"nonfinite_pose"} if bad_x is not None else {None})
            assert files[0] == files[1]
            a, b = _records(tmp_path / f"{name}-bulk.mcap"), _records(tmp_path / f"{name}-single.mcap")
            assert a == b
            poses = sum(t == "/slam/pose" for t, _s, _d in a)
            assert poses == (0 if bad_x is not None else sum(fox))
            assert sum(t == "/slam/estimate" for t, _s, _d in a) == n
    finally:
        host.close()
