"""The live dashboard: its feed against a real session (RMSE, tracks, ellipses, deltas), the page and its
assets with no external reference, the ``/v1/stream`` events of ``sofastslam serve --demo`` read with
httpx, and the page in a real headless Chromium against the same service: the robot listed, the map updating, an upload through the form reaching ``succeeded`` with its
plots shown. The browser test is skipped, with the reason, when no Chromium or Playwright is installed."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from _dashboard_browser import COLD_START_S, chromium_page, chromium_path, running_service
from _live import KIND, scenario, stream
from service.api import create_app
from service.dashboard import STATIC_DIR
from service.dashboard_feed import DashboardFeed, ellipse_2sigma
from service.manager import SessionManager
from service.messages import GroundTruth, TrueMap
from service.messages_batch import batch_payload
from service.options import SessionOptions
from service_helpers import api_config, write_small_log

WAIT = 120.0
#: issue 16's live cross-check is in this service (serve runs it by default: --crosscheck-every 60)
LIVE_CROSSCHECK = hasattr(SessionManager, "crosscheck_latest")


def test_ellipse_2sigma_is_the_scaled_eigen_decomposition() -> None:
    assert ellipse_2sigma([4.0, 0.0, 0.0, 1.0]) == (4.0, 2.0, 0.0)
    a, b, ang = ellipse_2sigma([1.0, 0.0, 0.0, 9.0])
    assert (a, b) == (6.0, 2.0) and abs(abs(ang) - math.pi / 2) < 1e-12
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.normal(size=(2, 2))
        cov = m @ m.T + 1e-3 * np.eye(2)
        a, b, ang = ellipse_2sigma(cov.ravel())
        u = np.array([math.cos(ang), math.sin(ang)])
        v = np.array([-math.sin(ang), math.cos(ang)])
        # the major axis is an eigenvector with eigenvalue (a/2)^2, the minor one with (b/2)^2
        np.testing.assert_allclose(cov @ u, (a / 2) ** 2 * u, atol=1e-9)
        np.testing.assert_allclose(cov @ v, (b / 2) ** 2 * v, atol=1e-9)
        assert a >= b > 0


def test_feed_frames_match_the_session_and_truth(tmp_path: Path) -> None:
    cfg, seq = scenario("r1", n_controls=240, particles=10)
    msgs = stream(cfg, seq)
    truth = [m for m in msgs if isinstance(m, GroundTruth)]
    true_map = [m for m in msgs if isinstance(m, TrueMap)]
    data = [m for m in msgs[1:] if not isinstance(m, (GroundTruth, TrueMap))]
    assert truth and true_map
    with SessionManager(None, None, SessionOptions(map_period_s=0.05, publish=False)) as m:
        feed = DashboardFeed(m, None, period_s=3600.0, min_step_m=0.25)  # sampled by hand below
        try:
            # truth published before the robot has a session is kept for it; invalid truth is refused
            for t in truth[: len(truth) // 2]:
                assert feed.take_truth("sofastslam/robots/r1/truth", t.model_dump_json().encode())
            assert not feed.take_truth("sofastslam/robots/r1/truth", b'{"stamp_ns": "soon"}')
            assert not feed.take_truth("sofastslam/robots/bad id/truth", truth[0].model_dump_json().encode())
            assert not feed.take_truth("other/robots/r1/truth", truth[0].model_dump_json().encode())
            s = m.configure(cfg)
            for msg in data:
                assert s.submit(KIND[type(msg)], msg)
            # the second half as a batching publisher sends it (docs/messages.md, "Batches"): 16 per sample
            rest = truth[len(truth) // 2:]
            for i in range(0, len(rest), 16):
                payload = batch_payload([(t, t.model_dump_json().encode()) for t in rest[i:i + 16]])
                assert feed.take_truth("sofastslam/robots/r1/batch", payload)
            assert not feed.take_truth("sofastslam/robots/r1/batch", b'{"truth": [{"stamp_ns": "soon"}]}')
            assert feed.take_truth("sofastslam/robots/r1/truth/map", true_map[0].model_dump_json().encode())
            assert s.wait_idle(WAIT)
            feed.sample(now=1e9)
            seen: dict = {}
            frames, gone = feed.frames_since(seen)
            assert gone == [] and [f["id"] for f in frames] == ["r1"]
            f = frames[0]

            # RMSE: the mean pose at every stamp that has a truth pose, exactly as computed here
            traj = s.trajectory()
            by_stamp = {t.stamp_ns: (t.x, t.y) for t in truth}
            errs = [(x - by_stamp[st][0]) ** 2 + (y - by_stamp[st][1]) ** 2
                    for st, (x, y, _th) in zip(traj.mean_stamps_ns, traj.mean) if st in by_stamp]
            assert len(errs) > 100 and f["rmse_epochs"] == len(errs)
            assert f["rmse_m"] == pytest.approx(math.sqrt(sum(errs) / len(errs)), rel=1e-12)

            # tracks: every kept point at least min_step from the previous one, starting at the first pose
            pts = np.array(f["track"]["points"])
            assert f["track"]["reset"] is True and len(pts) > 10
            assert np.all(np.hypot(*np.diff(pts, axis=0).T) >= 0.25 - 1e-3)
            np.testing.assert_allclose(pts[0], traj.mean[0][:2], atol=1e-3)
            tpts = np.array(f["truth_track"]["points"])
            np.testing.assert_allclose(tpts[0], [truth[0].x, truth[0].y], atol=1e-3)
            assert len(f["true_landmarks"]) == len(true_map[0].landmarks)

            # counters, the pose and its ellipse, the landmarks and theirs, as the session publishes them
            st, pose, mp = s.status(), s.pose(), s.map()
            assert f["status"]["controls"] == st.controls_processed == seq.n_controls
            assert f["status"]["observations"] == st.observations_processed
            assert f["pose"]["x"] == pose.x and f["pose"]["update_index"] == pose.update_index
            c = pose.covariance
            assert (f["pose"]["ellipse"]["a"], f["pose"]["ellipse"]["b"]) == ellipse_2sigma([c[0], c[1], c[3], c[4]])[:2]
            assert [lm["id"] for lm in f["landmarks"]] == [lm.id for lm in mp.landmarks] and mp.landmarks
            for got, lm in zip(f["landmarks"], mp.landmarks):
                a, b, _ = ellipse_2sigma(lm.covariance)
                assert (got["a"], got["b"]) == (round(a, 3), round(b, 3))
            assert f["crosscheck"] is None and f["crosscheck_available"] is False  # SessionOptions: off by default

            # nothing new: no frame; a restarted session resets the client's tracks
            feed.sample(now=2e9)
            assert feed.frames_since(seen) == ([], [])
            s2 = m.configure(cfg.model_copy(update={"seed": 7}))
            assert s2.wait_idle(WAIT)
            feed.sample(now=3e9)
            frames, _ = feed.frames_since(seen)
            assert len(frames) == 1 and frames[0]["track"]["reset"] is True
        finally:
            feed.close()


def test_feed_samples_only_while_a_stream_is_open() -> None:
    with SessionManager(None, None, SessionOptions(publish=False)) as m:
        with DashboardFeed(m, None, period_s=0.02) as feed:
            assert feed.wait(0, timeout=0.3) == 0  # nobody watching: the sessions are not read
            feed.attach()
            assert feed.wait(0, timeout=WAIT) > 0
            feed.detach()
            time.sleep(0.1)  # a sample under way when the viewer left may still finish
            t = feed.tick
            assert feed.wait(t, timeout=0.3) == t


def test_page_and_assets_are_served_from_the_package(tmp_path: Path) -> None:
    with TestClient(create_app(api_config(tmp_path / "data"))) as c:
        page = c.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assets = re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text)
        assert sorted(assets) == ["/static/dashboard.css", "/static/dashboard.js", "/static/evaluations.js"]
        for a in assets:
            assert c.get(a).status_code == 200
        assert c.get("/static/nope.js").status_code == 404
        # the endless stream is left out of the OpenAPI (generic clients and fuzzers would wait on it for ever)
        assert "/v1/stream" not in c.get("/openapi.json").json()["paths"]
    for f in STATIC_DIR.iterdir():  # no CDN, no external URL (the SVG namespace is a name, not a fetch)
        text = f.read_text()
        assert not re.search(r"https?://(?!www\.w3\.org/2000/svg)", text), f.name


# ---------------------------------------------------------------------------------------------- live service
@pytest.fixture(scope="module")
def demo_service(tmp_path_factory: pytest.TempPathFactory):
    """``sofastslam serve --demo`` (robot ``sim``, the paper's world with truth, 4 x real time)."""
    tmp = tmp_path_factory.mktemp("dashboard")
    with running_service(tmp, "--demo", "--demo-rate", "4") as (url, endpoint, log, proc):
        yield url, log


def _sse_events(url: str, n: int, kind: str = "robot") -> list[dict]:
    """The first ``n`` events named ``kind`` of an SSE stream, decoded."""
    out: list[dict] = []
    event = None
    with httpx.stream("GET", url, timeout=httpx.Timeout(COLD_START_S)) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == kind:
                out.append(json.loads(line[6:]))
                if len(out) == n:
                    return out
    return out


def _wait_for_pose(url: str, robot: str = "sim") -> None:
    """Until the robot has a pose (its first input processed: a cold numba compile comes first)."""
    deadline = time.monotonic() + COLD_START_S
    while httpx.get(f"{url}/v1/robots/{robot}/pose", timeout=30).status_code != 200:
        assert time.monotonic() < deadline, f"robot {robot} has no pose after {COLD_START_S} s"
        time.sleep(0.2)


def test_stream_pushes_consistent_deltas(demo_service) -> None:
    url, _log = demo_service
    _wait_for_pose(url)
    events = [e for e in _sse_events(url + "/v1/stream", 12) if e["id"] == "sim"]
    assert len(events) >= 4
    first = events[0]
    assert first["track"]["reset"] is True  # a new client gets the whole track first
    track = list(map(tuple, first["track"]["points"]))
    for prev, e in zip(events, events[1:]):
        assert e["version"] > prev["version"]
        new_round = e["status"]["controls"] < prev["status"]["controls"]  # the demo restarted its session
        assert not new_round or e["track"]["reset"]
        pts = list(map(tuple, e["track"]["points"]))
        if e["track"]["reset"]:  # a new demo round, or the track was thinned: start again
            track = pts
        elif pts and track:  # appended points continue the track, min_step apart
            assert math.dist(track[-1], pts[0]) >= 0.25 - 1e-3
            track += pts
        p = e["pose"]
        if p is None:  # only a session that has processed nothing yet (a new demo round) has no pose
            assert e["status"]["controls"] == 0 and e["status"]["observations"] == 0, e["status"]
            continue
        assert p["ellipse"]["a"] >= p["ellipse"]["b"] >= 0
        for lm in e["landmarks"]:
            assert lm["a"] >= lm["b"] >= 0
    last = events[-1]
    assert last["has_truth"] and last["true_landmarks"]
    assert last["crosscheck_available"] is LIVE_CROSSCHECK
    assert last["crosscheck"] is None or last["crosscheck"]["verdict"] in ("consistent", "drifting", "diverged")
    st = httpx.get(f"{url}/v1/robots/sim/status", timeout=30).json()
    assert st["controls_processed"] >= last["status"]["controls"]


# ---------------------------------------------------------------------------------------------- browser
BROWSER = chromium_path()
try:
    import playwright.sync_api  # noqa: F401
    PLAYWRIGHT = True
except ImportError:
    PLAYWRIGHT = False


@pytest.mark.skipif(BROWSER is None, reason="no Chromium installed (Debian: apt-get install -y chromium)")
@pytest.mark.skipif(not PLAYWRIGHT, reason="Playwright for Python is not installed (pip install playwright)")
def test_dashboard_in_chromium(demo_service, tmp_path: Path) -> None:
    url, serve_log = demo_service
    log = write_small_log(tmp_path / "upload.mcap", controls=200)
    with chromium_page(BROWSER) as page:
        try:
            page.goto(url + "/")
            # the demo robot is listed with its counters, and drawn
            page.wait_for_selector('#robots tr[data-robot="sim"]', timeout=COLD_START_S * 1000)
            page.wait_for_selector("#pose-marker-sim", timeout=COLD_START_S * 1000)
            # the marker and the map's update counter read in one script run (the page renders between two reads)
            first, first_update_s = page.evaluate(
                "() => [document.querySelector('#pose-marker-sim').getAttribute('transform'), "
                "document.querySelector('#map-sim').getAttribute('data-update')]")
            first_update = int(first_update_s)
            # the map updates as the pose changes: a later reading differs
            page.wait_for_function(
                "t => { const m = document.querySelector('#pose-marker-sim'); return m && m.getAttribute('transform') !== t; }",
                arg=first, timeout=COLD_START_S * 1000,
            )
            assert int(page.get_attribute("#map-sim", "data-update")) > first_update
            page.wait_for_function("() => document.querySelectorAll('#map-sim .landmark').length > 0",
                                   timeout=COLD_START_S * 1000)
            page.wait_for_function(
                "() => document.querySelector('#map-sim .track').getAttribute('points').split(' ').length > 2 && "
                "document.querySelector('#map-sim .truth-track').getAttribute('points').split(' ').length > 2",
                timeout=COLD_START_S * 1000,
            )
            # both counts in one script run: the page renders between two separate locator counts
            n_ellipses, n_landmarks = page.evaluate(
                "() => ['#map-sim .landmark-ellipse', '#map-sim .landmark'].map(s => document.querySelectorAll(s).length)")
            assert n_ellipses == n_landmarks
            assert page.locator("#map-sim .pose-ellipse").count() == 1
            row = page.locator('#robots tr[data-robot="sim"]')
            assert int(row.locator('[data-col="controls"]').inner_text()) > 0
            cc = row.locator('[data-col="crosscheck"]').inner_text()
            if not LIVE_CROSSCHECK:
                assert cc == "cross-check off in this service"
            page.wait_for_function(
                "() => /^[0-9.]+ \\(\\d+ epochs\\)$/.test("
                "document.querySelector('#robots tr[data-robot=\"sim\"] [data-col=\"rmse\"]').textContent)",
                timeout=COLD_START_S * 1000,
            )

            # an upload through the form, followed live, reaching succeeded with its plots shown
            page.set_input_files("#upload-file", str(log))
            page.fill("#upload-particles", "20")
            page.click("#upload-submit")
            page.wait_for_selector('#jobs tr[data-status="running"], #jobs tr[data-status="succeeded"]',
                                   timeout=COLD_START_S * 1000)
            page.wait_for_selector('#jobs tr[data-status="succeeded"]', timeout=COLD_START_S * 1000)
            page.wait_for_function(
                "() => { const imgs = [...document.querySelectorAll('#report-plots img.plot')];"
                " return imgs.length > 0 && imgs.every(i => i.complete && i.naturalWidth > 0); }",
                timeout=COLD_START_S * 1000,
            )
            assert page.locator("#report-summary tbody tr").count() > 5
            assert page.locator("#report-vs tbody tr").count() == 2  # the log has no truth: no #report-truth
            assert page.locator("#report-truth").count() == 0
            assert page.inner_text("#upload-error") == ""
            if LIVE_CROSSCHECK:  # the demo robot's GTSAM cross-check arrives and is shown with its figures
                page.wait_for_selector('#robots tr[data-robot="sim"] [data-col="crosscheck"][data-verdict]:not([data-verdict=""])',
                                       timeout=COLD_START_S * 1000)
                assert page.locator('#crosscheck-sim table.cc-figures tbody tr[data-key="filter_vs_smoother"]').count() == 1
            page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
        except BaseException:
            page.screenshot(path=str(tmp_path / "dashboard-failure.png"), full_page=True)
            print(f"screenshot: {tmp_path / 'dashboard-failure.png'}; service log: {serve_log}")
            raise
