"""The live cross-check's batch checks (issue 16, docs/crosscheck-live.md) on sessions streaming a
prefix of the paper's world: reports arrive and equal ``service.crosscheck.check_recording`` over the
same prefix of the recording; an injected heading offset turns the verdict within two checks while a
healthy seeded session stays consistent; a SIGKILL of the check worker loses nothing of the session,
the worker comes back and the next check arrives; a periodic check predicted to outrun its period is
skipped and counted; the dispatcher idles ``busy * (1 / cpu - 1)`` after each check."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from clients.simulator import SimConfig, simulate
from service.crosscheck import check_recording
from service.manager import SessionManager
from service.mcaplog import messages_from_sequence
from service.messages import Control, GroundTruth, Observations, RunConfig, TrueMap
from service.messages_crosscheck import CrosscheckReport
from service.options import SessionOptions
from service_helpers import COLD_START_S, wait_for

KIND = {Control: "control", Observations: "observations", GroundTruth: "truth", TrueMap: "truth_map"}
CHUNKS = 4
PREFIX = 3200  # messages: about 80 s of the paper's world
IGNORED = {"duration_s", "cpu_s"}  # wall and CPU time of the check itself


@pytest.fixture(scope="module")
def world() -> tuple[RunConfig, list[Any]]:
    cfg, seq = simulate(SimConfig(seed=7))
    msgs = list(messages_from_sequence(cfg, seq))
    return cfg.model_copy(update={"particles": 100, "seed": 3}), msgs[1:PREFIX]


def small(world: tuple[RunConfig, list[Any]]) -> tuple[RunConfig, list[Any]]:
    """A shorter, cheaper session for the tests that do not look at the verdict."""
    cfg, msgs = world
    return cfg.model_copy(update={"particles": 20}), msgs[:1200]


def options(**kw: Any) -> SessionOptions:
    return SessionOptions(**{"crosscheck_every_s": 3600.0, "crosscheck_cpu": 1.0, "map_period_s": 0.05, **kw})


def feed(s: Any, msgs: list[Any]) -> None:
    for msg in msgs:
        assert s.submit(KIND[type(msg)], msg)
    assert s.wait_idle(COLD_START_S)


def map_recorded(s: Any) -> bool:
    """The session's last update is in a recorded map (a check's window ends at the last map)."""
    return s._pub_map_index == s._update_index


def check_now(m: SessionManager, robot: str) -> CrosscheckReport:
    host = m.crosscheck
    before = host.state(robot).counters.checks_run
    assert host.request(robot)
    wait_for(lambda: host.state(robot).counters.checks_run > before, COLD_START_S, "the requested check")
    r = host.latest(robot)
    assert r is not None
    return r


def cut_at(rec: Path, dest: Path, stamp_ns: int) -> Path:
    """The recording's messages in file order up to its last /slam/map at ``stamp_ns`` (a check's window)."""
    with open(rec, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        items = list(reader.iter_messages(log_time_order=False))
    end = max(i for i, (_s, ch, m) in enumerate(items) if ch.topic == "/slam/map" and m.log_time == stamp_ns)
    with open(dest, "wb") as out:
        w = Writer(out)
        w.start()
        sids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summary.schemas.items()}
        cids = {cid: w.register_channel(ch.topic, ch.message_encoding, sids[ch.schema_id])
                for cid, ch in summary.channels.items()}
        for _s, ch, m in items[: end + 1]:
            w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return dest


def same_report(live: CrosscheckReport, offline: CrosscheckReport) -> None:
    assert live.model_dump(exclude=IGNORED) == offline.model_dump(exclude=IGNORED)


def recorded_reports(rec: Path) -> list[CrosscheckReport]:
    with open(rec, "rb") as f:
        return [CrosscheckReport.model_validate_json(m.data)
                for _s, _c, m in make_reader(f).iter_messages(topics=["/crosscheck"])]


def test_reports_equal_check_recording_and_a_heading_offset_turns_the_verdict(
        tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = world
    n = len(msgs) // CHUNKS
    reports: list[CrosscheckReport] = []
    with SessionManager(None, tmp_path, options()) as m:
        s = m.configure(cfg)
        for k in range(CHUNKS):
            feed(s, msgs[k * n:(k + 1) * n])
            if k == CHUNKS - 2:  # a heading offset injected mid-stream: the filter turns 0.5 rad, the data do not
                p = s.pose()
                s.reset((p.x, p.y, p.theta + 0.5))
            wait_for(lambda: map_recorded(s), COLD_START_S, "the last update in a recorded map")
            reports.append(check_now(m, cfg.robot_id))
        st = m.crosscheck.state(cfg.robot_id)
        verdict_events = [e for e in m.events.recent(cfg.robot_id) if e.kind == "crosscheck_verdict"]
        assert s.status().crosscheck_verdict == reports[-1].verdict
        assert s.status().crosscheck_checks == CHUNKS
        rec = s.recording_path
    assert [r.check_index for r in reports] == list(range(CHUNKS))
    assert st.history == reports and st.latest == reports[-1]
    # a healthy seeded session is consistent; the offset turns it within two checks
    assert [r.verdict for r in reports[:CHUNKS - 2]] == ["consistent"] * (CHUNKS - 2)
    assert any(r.verdict in ("drifting", "diverged") for r in reports[CHUNKS - 2:])
    changes = [reports[0].verdict] + [b.verdict for a, b in zip(reports, reports[1:]) if a.verdict != b.verdict]
    assert [e.reason for e in verdict_events] == changes
    # each report is check_recording over the same prefix of the recording
    assert recorded_reports(rec) == reports
    for r in reports:
        assert r.controls > 0 and r.epochs > 0
        cut = cut_at(rec, tmp_path / f"cut{r.check_index}.mcap", r.stamp_ns)
        same_report(r, check_recording([cut], check_index=r.check_index))


def test_sigkill_of_the_check_worker(tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = small(world)
    half = len(msgs) // 2
    with SessionManager(None, tmp_path, options(crosscheck_cpu=0.9)) as m:
        host = m.crosscheck
        s = m.configure(cfg)
        feed(s, msgs[:half])
        wait_for(lambda: map_recorded(s), COLD_START_S, "the last update in a recorded map")
        check_now(m, cfg.robot_id)  # the worker is up (and warm)
        # kill it while it holds a check: stopped first (SIGSTOP), so it cannot finish the check it is handed
        killed = host.check.pid
        assert killed is not None
        os.kill(killed, signal.SIGSTOP)
        assert host.request(cfg.robot_id)
        wait_for(lambda: host.running == cfg.robot_id, COLD_START_S, "the check handed to the stopped worker")
        os.kill(killed, signal.SIGKILL)
        feed(s, msgs[half:])  # the session estimates and records meanwhile
        assert s.status().received == len(msgs)
        wait_for(lambda: host.state(cfg.robot_id).counters.checks_failed >= 1, COLD_START_S, "the lost check counted")
        wait_for(lambda: host.check.pid not in (None, killed), COLD_START_S, "a new check worker")
        wait_for(lambda: not host.state(cfg.robot_id).pending, COLD_START_S, "the lost check asked again and answered")
        st = host.state(cfg.robot_id)
        assert st.counters.checks_run >= 2 and st.latest is not None and st.latest.check_index == st.counters.checks_run - 1
        assert host.idle_s == pytest.approx(host.busy_s * (1 / 0.9 - 1), rel=1e-9)
        rec = s.recording_path
    assert len(recorded_reports(rec)) == st.counters.checks_run


def test_periodic_checks_skip_what_would_outrun_the_period(tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = small(world)
    n = len(msgs) // CHUNKS
    every = 0.05  # stream seconds: a check of the prefix takes longer than that
    with SessionManager(None, tmp_path, options(crosscheck_every_s=every)) as m:
        host = m.crosscheck
        s = m.configure(cfg)
        for k in range(CHUNKS):
            feed(s, msgs[k * n:(k + 1) * n])
            tap = s.crosscheck
            wait_for(lambda: tap.next_due is not None and tap.next_due > tap.last_stamp
                     and not host.state(cfg.robot_id).pending, COLD_START_S, "the periodic request scheduled and handled")
        st = host.state(cfg.robot_id)
        assert st.counters.checks_run >= 1
        assert st.counters.checks_skipped >= 1
        assert st.counters.checks_requested == (st.counters.checks_run + st.counters.checks_skipped
                                                + st.counters.requests_dropped + st.counters.checks_failed)
        assert host.latest(cfg.robot_id).duration_s > every
        check_now(m, cfg.robot_id)  # a check asked for by hand is never skipped
