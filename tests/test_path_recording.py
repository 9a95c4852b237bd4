"""The recorded ``/slam/path`` is bounded in poses a second (``SessionOptions.path_poses_per_s``,
docs/recording.md): maps keep their period, fewer of them carry the path, and the last recorded path
is the session's final best path, whether it goes with the last map or is recorded after it."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from _live import KIND, scenario, stream
from service import foxglove
from service.manager import SessionManager
from service.messages import Control
from service.options import SessionOptions


def _run(tmp_path, rate: float, pause_every: int = 20):
    cfg, seq = scenario("pathrate", n_controls=240)
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.005, path_poses_per_s=rate)) as m:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
            if isinstance(msg, Control) and msg.seq % pause_every == 0:
                time.sleep(0.02)  # maps published between bursts
        assert s.wait_idle(120)
        time.sleep(0.3)  # idle: a map without its path gets the path recorded
        final = np.asarray(s.estimate().path, dtype=np.float64).reshape(-1, 3)
        path = s.recording_path
    topics: dict[str, list[tuple[int, bytes]]] = {"/slam/map": [], "/slam/path": []}
    with open(path, "rb") as f:
        for _sch, ch, msg in make_reader(f).iter_messages():
            if ch.topic in topics:
                topics[ch.topic].append((msg.log_time, msg.data))
    return topics, final


def _poses(data: bytes) -> np.ndarray:
    return np.asarray([[p["position"]["x"], p["position"]["y"]] for p in json.loads(data)["poses"]])


@pytest.mark.parametrize("rate", [0.0, 200.0, 1e-6])
def test_the_last_recorded_path_is_the_final_best_path(tmp_path, rate):
    topics, final = _run(tmp_path, rate)
    maps, paths = topics["/slam/map"], topics["/slam/path"]
    assert len(maps) >= 5, len(maps)
    if rate == 0:
        assert len(paths) == len(maps)  # 0: every map carries its path
    else:
        assert 1 <= len(paths) < len(maps), (len(paths), len(maps))
    assert paths[-1][0] == maps[-1][0]  # the last map's stamp
    np.testing.assert_array_equal(_poses(paths[-1][1]), final[:, :2])
    assert all(a[0] <= b[0] for a, b in zip(paths, paths[1:]))
    assert {t for t, _d in paths} <= {t for t, _d in maps}  # a path only at a map's stamp


def test_a_tiny_rate_records_the_first_and_the_last_non_empty_path_only(tmp_path):
    topics, final = _run(tmp_path, 1e-6)
    paths = topics["/slam/path"]
    sizes = [len(_poses(d)) for _t, d in paths]
    # an empty path (a map before the first epoch) costs nothing and leaves the next path due
    assert len([n for n in sizes if n]) == 2, sizes
    assert sizes[-1] == len(final) > 0


def test_a_path_item_is_written_alone(tmp_path):
    from service.recorder import RecorderHost

    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.25]])
    host = RecorderHost()
    try:
        rec = host.open(tmp_path / "r.mcap")
        rec.write_path(5, "r1", poses)
        rec.close()
    finally:
        host.close()
    with open(tmp_path / "r.mcap", "rb") as f:
        got = [(ch.topic, m.log_time, m.data) for _s, ch, m in make_reader(f).iter_messages()
               if ch.topic.startswith("/slam")]
    assert [(t, s) for t, s, _d in got] == [("/slam/path", 5)]
    assert got[0][2] == foxglove.poses_in_frame_json(5, poses)


def test_path_poses_per_s_refuses_a_negative_or_infinite_rate():
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="path_poses_per_s"):
            SessionOptions(path_poses_per_s=bad)
