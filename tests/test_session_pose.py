"""service/session_pose.py: ``pose_json_run`` (one template per run, the floats' texts from msgspec) writes
exactly the bytes of ``pose_json_run_fmt`` (one ``%`` format per update, ``%r`` floats: what it replaced) and of
``pose_json`` update by update, for runs of the paper's world and for edge values; valid runs parse as
PoseEstimate (docs/live-performance.md, "The sixth pass")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.messages import PoseEstimate
from service.session_pose import pose_head, pose_json, pose_json_run, pose_json_run_fmt

HEAD = pose_head("r-1")
COV = "[0.01,0.0,0.0,0.0,0.02,0.0,0.0,0.0,0.001]"


def _run(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return dict(head=HEAD, trigger="control", stamps=(25_000_000 * (np.arange(n) + 1)).tolist(),
                seqs=list(range(3, 3 + n)), xs=rng.normal(0, 30, n).tolist(), ys=rng.normal(0, 30, n).tolist(),
                ths=rng.uniform(-math.pi, math.pi, n).tolist(), ui0=40, c0=37, dc=1, epochs=4, cov=COV,
                cov_stamp="975000000", states=["tracking"] * n)


def _both(a: dict) -> list[bytes]:
    args = (a["head"], a["trigger"], a["stamps"], a["seqs"], a["xs"], a["ys"], a["ths"], a["ui0"], a["c0"], a["dc"],
            a["epochs"], a["cov"], a["cov_stamp"], a["states"])
    fast, ref = pose_json_run(*args), pose_json_run_fmt(*args)
    assert fast == ref
    return fast


@pytest.mark.parametrize("n", [1, 2, 9, 64])
def test_a_run_is_the_one_by_one_bytes_and_pose_json_of_each_update(n: int) -> None:
    a = _run(n, n)
    out = _both(a)
    assert len(out) == n
    for k, data in enumerate(out):
        assert data == pose_json(HEAD, a["stamps"][k], 40 + k, "control", a["seqs"][k], a["xs"][k], a["ys"][k],
                                 a["ths"][k], COV, "975000000", "tracking", 37 + k, 4)
        est = PoseEstimate.from_json(data)
        assert (est.x, est.y, est.theta, est.update_index, est.controls_processed) == (
            a["xs"][k], a["ys"][k], a["ths"][k], 40 + k, 37 + k)


EDGES = [-0.0, 0.0, 1e-4, math.nextafter(1e-4, 0.0), 1e-5, 5e-324, 1e16, math.nextafter(1e16, 0.0), 1e300,
         -1.7976931348623157e308, 10.00001, 3, True, None, math.nan, math.inf, -math.inf, np.float64(0.25)]


@pytest.mark.parametrize("v", EDGES, ids=repr)
@pytest.mark.parametrize("col", ["xs", "ys", "ths"])
def test_an_edge_value_in_any_float_column_gives_the_same_bytes(v: object, col: str) -> None:
    a = _run(5, 1)
    a[col] = a[col][:2] + [v] + a[col][3:]
    _both(a)


@pytest.mark.parametrize("change", [
    {"seqs": [1, None, 3, 4, 5]}, {"seqs": [1, True, 3, 4, 5]}, {"seqs": [1, 2.0, 3, 4, 5]},
    {"stamps": [1, 2, 3, 2**64 - 1, 2**70]}, {"stamps": [0, 1, 2, 3, 4.5]},
    {"states": ["tracking", "degraded", "degraded", "lost", "tracking"]}, {"states": ["a%sb", "a%sb", "x", "%d", "%"]},
    {"states": ["100%"] * 5}, {"states": ["tracking", 7, "x", "y", "z"]}, {"states": ("tracking",) * 5},
    {"head": pose_head("r%d")}, {"trigger": "observations"}, {"cov": "null", "cov_stamp": "null"},
    {"dc": 0}, {"dc": -2}, {"ui0": 0, "c0": 0}, {"epochs": 0}, {"ui0": 2.0}, {"epochs": 3.0},
    {"xs": [1.0, 2.0]}, {"states": ["tracking"] * 7},  # lengths that differ: zip's shortest, as before
], ids=lambda c: ",".join(c))
def test_edge_fields_give_the_same_bytes(change: dict) -> None:
    a = _run(5, 2)
    a.update(change)
    _both(a)


def test_an_empty_run_is_empty() -> None:
    a = _run(0, 3)
    assert _both(a) == []
