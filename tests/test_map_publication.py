"""The map publication's cheaper paths give the same outputs (docs/live-performance.md, "The map publication
without its model").

- ``Recorder.write_map_json(stamp, data, path)`` (the session's path: no model parsed) records the same
  messages, byte for byte, as ``Recorder.write_map(model, path, data=data)``; a session's recorded maps are
  stamped with their JSON's own ``stamp_ns``, and their paths are the map's estimate's.
- A checkpoint keeps a particle set's path history as its ``n_hist`` used rows: the restored arrays have
  the live shape and rows, zeros above; a restore grows and halves its history afterwards as a full copy
  does (bit for bit).
- ``session_view.path_stamps`` reads the worker's stamps in place: the values of a copy's lookup, and the
  array can grow again afterwards (no buffer left exported).
"""

from __future__ import annotations

import copy
import time
from array import array

import numpy as np
import pytest
from mcap.reader import make_reader

from _estimate_checks import assert_same_estimate
from _live import CHANNEL, KIND, scenario, stream
from estimators.base import Estimate, FilterConfig, make_estimator
from service import session_checkpoint
from service.messages import MapEstimate
from service.options import SessionOptions
from service.recorder import Recorder, RecorderHost
from service.session import RobotSession
from service.session_view import build_map, path_stamps

WAIT = 300.0  # a cold numba compile on a busy machine


def _messages(path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _s, ch, m in make_reader(f).iter_messages()]


def _run(est, seq, start: int, stop: int) -> None:
    before, dts = seq.epoch_control_index(), seq.dts()
    for e in range(start, min(stop, seq.n_epochs)):
        for k in range(0 if e == 0 else int(before[e - 1]), int(before[e])):
            est.predict(seq.controls[k], float(dts[k]))
        z, ids = seq.epoch(e)
        est.update(z, ids if seq.has_ids else None)


@pytest.fixture(scope="module")
def estimates():
    cfg, seq = scenario("mp", n_controls=400, particles=20)
    est = make_estimator("sofastslam", FilterConfig.from_sequence(seq, particles=20), np.random.default_rng(5))
    out = []
    for chunk in range(4):
        _run(est, seq, chunk * 8, chunk * 8 + 8)
        out.append(est.estimate())
    return cfg, out


def test_write_map_json_records_the_bytes_of_write_map(tmp_path, estimates):
    cfg, ests = estimates
    maps = [build_map("mp", e, 10**9 + 7 * k, 3 + k) for k, e in enumerate(ests)]
    paths = [ests[0].path, None, np.zeros((0, 3)), ests[3].path[::-1]]  # a path, none, empty, not contiguous
    host = RecorderHost()
    try:
        a = host.open(tmp_path / "model.mcap")
        b = host.open(tmp_path / "json.mcap")
        for rec in (a, b):
            rec.write_input(cfg)
        for m, p in zip(maps, paths):
            data = m.to_json()
            a.write_map(m, p, data=data)
            b.write_map_json(m.stamp_ns, data, p)
        a.close()
        b.close()
    finally:
        host.close()
    ma, mb = _messages(tmp_path / "model.mcap"), _messages(tmp_path / "json.mcap")
    slam = [t for t in ma if t[0].startswith("/slam/")]
    assert {t[0] for t in slam} == {"/slam/map", "/slam/landmarks", "/slam/path"}
    assert len([t for t in slam if t[0] == "/slam/map"]) == len(maps)
    assert ma == mb


def test_a_sessions_recorded_maps_carry_their_own_stamps(tmp_path):
    cfg, seq = scenario("stamps", n_controls=240, particles=10)
    s = RobotSession(cfg, options=SessionOptions(map_period_s=0.01, record=True, path_poses_per_s=0),
                    recordings_dir=tmp_path)
    try:
        for k, m in enumerate(stream(cfg, seq)[1:]):
            assert s.submit_raw(KIND[type(m)], type(m), m.to_json(), CHANNEL[type(m)])
            if k % 60 == 0:
                assert s.wait_idle(WAIT)
                time.sleep(0.02)  # a map is due when the next input is processed
        assert s.wait_idle(WAIT)
        path = s.recording_path
    finally:
        s.close()
    msgs = _messages(path)
    maps = [(t, d) for topic, t, d in msgs if topic == "/slam/map"]
    paths = [t for topic, t, _d in msgs if topic == "/slam/path"]
    assert len(maps) >= 3
    assert [t for t, _d in maps] == [MapEstimate.model_validate_json(d).stamp_ns for _t, d in maps]
    assert paths == [t for t, _d in maps]  # each map's path, at its stamp
    assert MapEstimate.model_validate_json(maps[-1][1]) == s.map()


@pytest.mark.parametrize("history_max", [0, 24], ids=["unbounded", "halved"])
def test_checkpoint_keeps_the_used_history_rows_and_continues_as_a_full_copy(history_max):
    _cfg, seq = scenario("rows", n_controls=2400, particles=10)
    assert seq.n_epochs > 260  # the unbounded history grows past its first 256 rows after the checkpoint
    est = make_estimator("sofastslam", FilterConfig.from_sequence(seq, particles=10, path_history_max=history_max),
                         np.random.default_rng(2))
    _run(est, seq, 0, 200 if history_max == 0 else 37)
    ps = est.ps
    n, cap = ps.n_hist, ps.hist_poses.shape[0]
    assert 0 < n < cap
    ck = session_checkpoint.take(est)
    deep = copy.deepcopy(est)
    r = ck.restore()
    for name in ("hist_poses", "hist_parent"):
        live, got = getattr(ps, name), getattr(r.ps, name)
        assert got.shape == live.shape and got.dtype == live.dtype
        np.testing.assert_array_equal(got[:n], live[:n])
        assert not np.any(got[n:])
        assert not np.shares_memory(got, live)
    again = ck.restore()
    assert again.ps.hist_poses is not r.ps.hist_poses
    for e in (r, deep, again):
        _run(e, seq, 200 if history_max == 0 else 37, seq.n_epochs)
    assert r.ps.hist_poses.shape[0] > cap or history_max  # grown (unbounded) or halved on the way
    assert_same_estimate(r.estimate(), deep.estimate())
    assert_same_estimate(again.estimate(), deep.estimate())
    assert r.rng.random() == deep.rng.random()


def _path_stamps_copy(est: Estimate, update_stamps: array, start: int) -> list[int]:
    """The lookup on a copy of the stamps (what session_view.path_stamps did before)."""
    idx = np.asarray(est.path_stamps_index, dtype=np.int64).reshape(-1) - start
    if not len(update_stamps):
        return [0] * len(idx)
    us = np.array(update_stamps, dtype=np.int64)
    ok = (idx >= 0) & (idx < len(us))
    out = np.zeros(len(idx), dtype=np.int64)
    out[ok] = us[idx[ok]]
    return out.tolist()


@pytest.mark.parametrize("start, n_stamps", [(0, 0), (0, 5), (3, 5), (10, 40), (2, 12)])
def test_path_stamps_reads_the_stamps_in_place(estimates, start, n_stamps):
    _cfg, ests = estimates
    e = ests[-1]
    us = array("q", range(10**9, 10**9 + 1000 * n_stamps, 1000))
    got = path_stamps(e, us, start)
    assert got.dtype == np.int64 and len(got) == len(e.path_stamps_index)
    assert got.tolist() == _path_stamps_copy(e, us, start)
    us.append(5)  # no buffer of it left exported: the worker appends again
    del us[:1]
