"""The session's cheaper checkpoint (service/session_checkpoint.py) and its map in one pass (session_view.map_json).

- A checkpoint restores an estimator that continues bit for bit as a ``copy.deepcopy`` of it (today's
  checkpoint) and as the live one, for every estimator; it aliases nothing the live one mutates (restored
  twice, after the live one ran on, it continues the same again) and its Generator draws the same numbers.
- ``map_json`` parses to exactly ``build_map``'s model (its bytes are the model's ``to_json``), on real
  estimates of every estimator and on values pydantic and msgspec might format differently.
- A session publishes a map only after an update: no update since the last map, no new map (the same
  bytes, nothing more recorded); what it records on ``/slam/map`` parses as the map its readers see.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import replace

import numpy as np
import pytest

from _estimate_checks import assert_same_estimate
from _live import CHANNEL, KIND, scenario, stream
from estimators.base import Estimate, FilterConfig, estimator_names, make_estimator
from service import session_checkpoint
from service.messages import MapEstimate
from service.messages_base import MAX_LANDMARKS_IN_MAP
from service.options import SessionOptions
from service.session import RobotSession
from service.session_view import build_map, map_json

WAIT = 300.0  # a cold numba compile on a busy machine

@pytest.fixture(scope="module")
def world():
    cfg, seq = scenario("ck", n_controls=900, particles=20)
    return cfg, seq


def _steps(seq, start: int, stop: int):
    """(control index range, epoch) of epochs ``start .. stop-1``."""
    before = seq.epoch_control_index()
    out = []
    for e in range(start, min(stop, seq.n_epochs)):
        k0 = 0 if e == 0 else int(before[e - 1])
        out.append((range(k0, int(before[e])), e))
    return out


def _run(est, seq, steps) -> None:
    dts = seq.dts()
    for ks, e in steps:
        for k in ks:
            est.predict(seq.controls[k], float(dts[k]))
        z, ids = seq.epoch(e)
        est.update(z, ids if seq.has_ids else None)


@pytest.mark.parametrize("mid", [False, True], ids=["at-epoch", "mid-interval"])
@pytest.mark.parametrize("name", estimator_names())
def test_restored_checkpoint_continues_bit_for_bit_as_deepcopy(world, name, mid):
    cfg, seq = world
    fcfg = FilterConfig.from_sequence(seq, particles=20, path_history_max=16)  # the history is halved on the way
    est = make_estimator(name, fcfg, np.random.default_rng(7))
    half = seq.n_epochs // 2
    _run(est, seq, _steps(seq, 0, half))
    rest = _steps(seq, half, seq.n_epochs)
    if mid:  # taken between two epochs, the equivariant interval open (docs/equivariant.md): nothing read first
        ks, e = rest[0]
        dts = seq.dts()
        for k in ks[: len(ks) // 2]:
            est.predict(seq.controls[k], float(dts[k]))
        rest[0] = (ks[len(ks) // 2:], e)
    ck = session_checkpoint.take(est)
    deep = copy.deepcopy(est)
    a = ck.restore()
    assert type(a) is type(est) and a is not est
    _run(deep, seq, rest)
    _run(a, seq, rest)
    _run(est, seq, rest)  # the live one runs on: the checkpoint must not change with it
    assert_same_estimate(a.estimate(), deep.estimate())
    assert_same_estimate(a.estimate(), est.estimate())
    b = ck.restore()  # restored again after all that: the same continuation
    _run(b, seq, rest)
    assert_same_estimate(b.estimate(), deep.estimate())
    assert a.rng.random() == deep.rng.random() == est.rng.random() == b.rng.random()


def test_checkpoint_copies_arrays_and_shares_only_immutables(world):
    cfg = FilterConfig.from_sequence(world[1], particles=5)
    est = make_estimator("sofastslam", cfg, np.random.default_rng(1))
    ck = session_checkpoint.take(est)
    r = ck.restore()
    assert r.config is est.config  # frozen: shared
    assert r.ps is not est.ps and r.ps.poses is not est.ps.poses
    for k, v in vars(est.ps).items():
        if isinstance(v, np.ndarray):
            assert not np.shares_memory(v, getattr(r.ps, k)), k
    est.ps.poses[:] = 99.0
    assert not np.any(ck.restore().ps.poses == 99.0)


def _fake(n: int, values: float) -> Estimate:
    return Estimate(
        pose=np.array([1e-5, -0.0, 3.0e20]), pose_cov=np.full(9, 1e-300), landmark_ids=np.arange(n, dtype=np.int64),
        landmarks=np.full((n, 2), values), landmark_covs=np.full((n, 2, 2), 0.1 + 0.2), n_eff=-1e-12,
        particles=3, path=np.zeros((0, 3)), path_stamps_index=np.zeros(0, dtype=np.int64),
    )


@pytest.mark.parametrize("name", estimator_names())
def test_map_json_parses_to_build_maps_model(world, name):
    cfg, seq = world
    est = make_estimator(name, FilterConfig.from_sequence(seq, particles=20), np.random.default_rng(3))
    for chunk in range(3):
        _run(est, seq, _steps(seq, chunk * 10, chunk * 10 + 10))
        e = est.estimate()
        data = map_json("r-1", e, 123_456_789 + chunk, 40 + chunk)
        m = build_map("r-1", e, 123_456_789 + chunk, 40 + chunk)
        assert MapEstimate.model_validate_json(data) == m
        assert len(m.landmarks) == len(e.landmark_ids) > 0


@pytest.mark.parametrize("n, v", [(0, 0.0), (3, 1e-7), (2, -123456789.123456789), (1, 5e-324)])
def test_map_json_edge_values(n, v):
    e = _fake(n, v)
    data = map_json("r", e, 0, 0)
    m = build_map("r", e, 0, 0)
    assert MapEstimate.model_validate_json(data) == m
    assert json.loads(data) == json.loads(m.to_json())
    assert m.n_eff == 0.0


def test_map_json_refuses_more_landmarks_than_a_map_holds():
    e = replace(_fake(1, 1.0), landmark_ids=np.arange(MAX_LANDMARKS_IN_MAP + 1, dtype=np.int64))
    with pytest.raises(ValueError, match="expected at most"):
        map_json("r", e, 0, 0)


def test_no_new_map_without_an_update(tmp_path):
    cfg, seq = scenario("nomap", n_controls=240, particles=10)
    s = RobotSession(cfg, options=SessionOptions(map_period_s=0.02, record=True), recordings_dir=tmp_path)
    published: list[bytes] = []
    try:
        s._pub_map = type("Pub", (), {"put": lambda self, d: published.append(d)})()
        for m in stream(cfg, seq)[1:]:
            assert s.submit_raw(KIND[type(m)], type(m), m.to_json(), CHANNEL[type(m)])
        assert s.wait_idle(WAIT)
        n, last = len(published), s._view.map_json
        assert n >= 1 and published[-1] == last
        assert MapEstimate.model_validate_json(last) == s.map()
        assert s.map().update_index == s._update_index
        time.sleep(0.3)  # 15 map periods with no update: no map is built or published again
        assert len(published) == n and s._view.map_json is last
        assert s._pub_map_index == s._update_index
    finally:
        s.close()
