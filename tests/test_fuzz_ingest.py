"""Thousands of hostile Zenoh messages beside a valid robot, over a real loopback Zenoh session.

The generators are ``clients/hostile.py`` (hypothesis draws here, a seeded numpy Generator in
``sofastslam fuzz``); ``clients/fuzz_stream.py`` interleaves them with the valid robot's stream.
What must hold afterwards (issue 11): the service and its recorder's writer are alive, every
session answers, the valid robot's estimate is bit-identical to an offline run of its messages,
each of its counters (rejected by reason, dropped, late, config errors) equals what was aimed at
it (``clients/hostile_expect.py``), and every message put is accounted for by exactly one counter
(``LiveService.accounting()``).

Bounded: a fixed number of derandomized examples of a large batch each, no shrinking (each
example drives a live service), every wait sized for a cold numba compile on a busy machine.
"""

from __future__ import annotations

import functools
import itertools
import json

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from _live import assert_same_estimate, offline, scenario, stream
from clients.fuzz_stream import Sender, stream_with_hostile
from clients.hostile import CLASSES, OWN, Context, StrategyDraw, count_by_class, draw_hostile, hostile_messages
from clients.hostile_expect import Harmful, Tally, expected_outcome
from clients.publish import open_client_session
from service.ingest import LiveService
from service.messages import RunConfig
from service.options import SessionOptions
from service.zenoh_config import free_endpoint, make_config

WAIT = 300.0  # a cold compile on a busy machine; never a race
EXAMPLES = 8
HOSTILE_PER_EXAMPLE = 600  # about 8 choices each: well within hypothesis' 8192 per example
OPTIONS = SessionOptions(
    map_period_s=0.05,
    reorder_window_s=1.0,  # the valid stream's swapped pairs are put back in order even under load
    max_payload_bytes=64 * 1024,  # the limits' code paths with cheaper oversize payloads
    max_map_payload_bytes=256 * 1024,
)
OTHERS = ("h0", "h1", "h2", "h3")


class Env:
    def __init__(self, svc: LiveService, zs) -> None:
        self.svc = svc
        self.zs = zs
        self.sent = 0
        self.examples = itertools.count()
        self.done = 0
        self.by_class: dict[str, int] = {}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    ep = free_endpoint()
    svc = LiveService(make_config(listen=[ep]), tmp_path_factory.mktemp("fuzz"), OPTIONS)
    try:
        with open_client_session([ep]) as zs:
            e = Env(svc, zs)
            yield e
            hostile = sum(n for c, n in e.by_class.items() if c != "valid")
            print(f"\nfuzz: {e.done} examples, {e.sent} messages put, {hostile} hostile: {sorted(e.by_class.items())}")
    finally:
        svc.close()


def _ctx(robot: str) -> Context:
    return Context(valid_robot=robot, others=OTHERS, max_payload_bytes=OPTIONS.max_payload_bytes,
                   max_map_payload_bytes=OPTIONS.max_map_payload_bytes)


@functools.lru_cache(maxsize=1)
def _short_stream() -> tuple[RunConfig, list]:
    cfg, seq = scenario("valid", n_controls=80)
    return cfg, stream(cfg, seq)


@settings(max_examples=200, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_messages_aimed_at_the_valid_robot_change_nothing_by_construction(data):
    """No Zenoh: every own-target message is invalid, oversize, on an unknown channel, a refused
    config, a duplicate seq or a late stamp (the claim the live test relies on)."""
    cfg, msgs = _short_stream()
    ctx = _ctx("valid")
    for m in msgs[1:60]:
        if type(m).__name__ != "TrueMap":
            ctx.note_valid({"Control": "control", "Observations": "observations", "GroundTruth": "truth"}[type(m).__name__],
                           m.to_json())
    ctx.note_processed(ctx.last_stamp_ns - 100_000_000)
    own = [c for c in CLASSES if c.target == OWN]
    batch = data.draw(hostile_messages(ctx, own, max_size=30))
    assert all(h.target == OWN for h in batch)
    for h in batch:
        expected_outcome(h, ctx, cfg, OPTIONS.max_particles)  # raises Harmful otherwise


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    phases=[Phase.generate],  # no shrinking: each example drives the live service
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large],
)
@given(data=st.data())
def test_hostile_messages_beside_a_valid_robot(env, data):
    rid = f"valid{next(env.examples)}"  # a fresh session per example (the id shapes no draw)
    cfg, seq = scenario(rid, seed=data.draw(st.integers(0, 1000), label="scenario seed"), n_controls=240, particles=10)
    msgs = stream(cfg, seq)
    svc = env.svc
    ctx = _ctx(rid)

    def status():
        s = svc.manager.get(rid)
        return None if s is None else s.status()

    # Nothing raises while drawing (hypothesis replays a failing example and needs the same draws):
    # problems are collected and asserted once the stream is done.
    tally = Tally()  # what the valid robot's session must count, message by message
    violations: list[object] = []

    def check(h) -> None:
        if h.target == OWN:
            try:
                tally.add(*expected_outcome(h, ctx, cfg, OPTIONS.max_particles))
            except Harmful as exc:
                violations.append(exc)

    sender = Sender(env.zs, rid)
    try:
        res = stream_with_hostile(sender, msgs, ctx, StrategyDraw(data.draw), HOSTILE_PER_EXAMPLE, status,
                                  on_hostile=check)
    finally:
        sender.close()
    env.sent += sender.sent  # also when the example is interrupted: the service got them
    for name, n in res.by_class.items():
        env.by_class[name] = env.by_class.get(name, 0) + n
    assert not violations, f"own-target messages that could change the valid robot's state: {violations[:5]}"
    assert res.sent_hostile + res.refused >= HOSTILE_PER_EXAMPLE and res.sent_valid == len(msgs)
    assert not res.stalled, "the valid robot's session stopped taking its messages"
    assert svc.wait_idle(WAIT), "the service did not become idle"

    # every message put is in exactly one counter
    acc = svc.accounting()
    breakdown = {k2: v for k2, v in acc.items() if k2 != "handled"}
    assert acc["handled"] == env.sent, (acc["handled"], env.sent, res.by_class)
    assert sum(breakdown.values()) == acc["handled"], breakdown

    # the valid robot: everything processed, nothing else, and exactly the offline estimate
    s = svc.manager.get(rid)
    st_ = s.status()
    assert (st_.controls_processed, st_.observations_processed, st_.truth_received) == (
        seq.n_controls, seq.n_epochs, seq.n_controls), st_
    assert not st_.closed and st_.diverged == 0 and not st_.time_jump_back
    # ... and each message aimed at it is counted where its reason says (clients/hostile_expect.py)
    assert tally.differences(st_) == {}, st_.last_config_error
    assert_same_estimate(s.estimate(), offline(cfg, seq))

    # the writer is alive and was never restarted; every session answers
    health = svc.manager.recorder_health()
    assert health is not None and health.alive and health.restarts == 0, health
    for sess in svc.manager.sessions():
        assert not sess.closed, sess.robot_id
        sst = sess.status()
        assert not sst.closed
        sess.map()
        sess.trajectory()
        json.loads(sess.snapshot().to_json())
    env.done += 1


def _filled_ctx(cfg: RunConfig, seq) -> Context:
    ctx = _ctx(cfg.robot_id)
    for m in stream(cfg, seq)[1:60]:
        if type(m).__name__ == "Control":
            ctx.note_valid("control", m.to_json())
    ctx.note_processed(ctx.last_stamp_ns - 50_000_000)
    return ctx


def test_generators_cover_every_class_and_are_reproducible():
    """The seeded numpy draw reaches every class of the one description, and replays exactly."""
    import numpy as np

    from clients.hostile import RngDraw

    cfg, seq = scenario("valid", n_controls=80)
    runs = []
    for _ in range(2):
        ctx, d = _filled_ctx(cfg, seq), RngDraw(np.random.default_rng(0))
        runs.append([h for _ in range(10000) for h in draw_hostile(d, ctx)])
    seen = count_by_class(runs[0])
    assert {c.name for c in CLASSES} <= set(seen), {c.name for c in CLASSES} - set(seen)
    assert set(seen) - {c.name for c in CLASSES} <= {"late_fallback", "duplicate_fallback"}
    assert [(h.key, h.payload) for h in runs[0]] == [(h.key, h.payload) for h in runs[1]]


@pytest.mark.slow
def test_fuzz_command_end_to_end(tmp_path):
    """``sofastslam fuzz`` against a real ``serve`` subprocess (small N; the figures themselves, RSS
    and latency, are printed by the command, not asserted here)."""
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "clients.cli", "fuzz", "--messages", "1500", "--seed", "3", "--json",
         "--keep", str(tmp_path / "data")],
        capture_output=True, text=True, timeout=900,
    )
    assert r.returncode in (0, 1), r.stderr[-2000:]  # 1: a target missed (e.g. p99 on a loaded machine)
    res = json.loads(r.stdout)
    assert not res["crashed"] and res["service_exit_code"] in (0, -15)
    assert res["dead_sessions"] == [] and res["sessions"] >= 5
    assert res["handled"] == res["sent"] and res["ingest_sum"] == res["handled_total"]
    assert res["sent_hostile"] + res["refused_by_zenoh"] >= 1500
    assert res["valid_pose_equal_offline"]["equal"], res["valid_pose_equal_offline"]
    assert res["valid_counters_differ"] == {} and res["harmful_generated"] == []
    assert res["targets"]["writer restarts 0"] and res["targets"]["crashes 0"]
    assert (tmp_path / "data" / "recordings").is_dir()
