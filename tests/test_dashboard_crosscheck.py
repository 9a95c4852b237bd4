"""The GTSAM cross-check on the dashboard (service/dashboard_crosscheck.py, docs/dashboard.md): the feed
carries a robot's latest ``CrosscheckReport`` (X1's model, built here) with its figures and age, and the
page renders it (headless Chromium, the page served from the package by a plain file server: the
rendering of a real frame, independent of a service with live cross-checks).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from _dashboard_browser import chromium_page, chromium_path
from _live import KIND, scenario, stream
from service.dashboard import STATIC_DIR
from service.dashboard_crosscheck import FIGURE_KEYS, crosscheck_frame, crosscheck_source
from service.dashboard_feed import DashboardFeed
from service.manager import SessionManager
from service.messages import GroundTruth, TrueMap
from service.messages_crosscheck import CrosscheckFigures, CrosscheckReport
from service.options import SessionOptions

WAIT = 120.0


def report(robot: str = "r1", index: int = 0, stamp_ns: int = 30 * 10**9, verdict: str = "consistent") -> CrosscheckReport:
    return CrosscheckReport(
        robot_id=robot, check_index=index, window_start_stamp_ns=10**9, stamp_ns=stamp_ns, controls=240, epochs=30,
        verdict=verdict, reasons=["filter vs smoother position RMSE 0.412 m <= 1.5 m"],
        filter_vs_smoother=CrosscheckFigures(position_rmse_m=0.412, heading_rmse_rad=0.01, final_position_error_m=0.3,
                                             landmark_rmse_m=0.25, landmarks_matched=12, nees_mean=2.9, nees_count=30,
                                             poses=240),
        filter_vs_reference=CrosscheckFigures(position_rmse_m=0.8, heading_rmse_rad=0.02, poses=240),
        filter_vs_truth=CrosscheckFigures(position_rmse_m=1.1, heading_rmse_rad=0.03, poses=240),
        smoother_vs_truth=CrosscheckFigures(position_rmse_m=0.6, poses=240),
        thresholds={"drifting_position_rmse_m": 1.5}, duration_s=0.75,
    )


class WithCrosscheck:
    """A session manager with ``crosscheck_latest`` (the method helper X2 adds to SessionManager)."""

    def __init__(self, manager: SessionManager) -> None:
        self.manager = manager
        self.reports: dict[str, Any] = {}
        self.fail = False

    def sessions(self) -> list[Any]:
        return self.manager.sessions()

    def crosscheck_latest(self, robot_id: str) -> CrosscheckReport | None:
        if self.fail:
            raise RuntimeError("the cross-check host is gone")
        return self.reports.get(robot_id)


def test_frame_is_the_report_in_page_units() -> None:
    r = report()
    f = crosscheck_frame(r, age_s=3.5, live_stamp_ns=32 * 10**9)
    assert f["verdict"] == "consistent" and f["reasons"] == r.reasons and f["check_index"] == 0
    assert (f["window_start_s"], f["stamp_s"], f["controls"], f["epochs"]) == (1.0, 30.0, 240, 30)
    assert f["age_s"] == 3.5 and f["behind_s"] == 2.0 and f["duration_s"] == 0.75
    assert [g["key"] for g in f["figures"]] == ["filter_vs_smoother", "filter_vs_reference", "filter_vs_truth",
                                               "smoother_vs_truth"]  # reference_vs_truth is None: left out
    vs = f["figures"][0]
    assert vs["label"] == dict(FIGURE_KEYS)["filter_vs_smoother"]
    assert vs["position_rmse_m"] == 0.412 and vs["heading_rmse_deg"] == pytest.approx(math.degrees(0.01), rel=1e-15)
    assert (vs["landmark_rmse_m"], vs["landmarks_matched"], vs["nees_mean"], vs["poses"]) == (0.25, 12, 2.9, 240)
    assert f["figures"][3]["heading_rmse_deg"] is None
    assert crosscheck_frame(r, age_s=-1.0, live_stamp_ns=None)["behind_s"] is None
    json.dumps(f, allow_nan=False)  # the SSE data is plain JSON


def test_source_is_the_managers_method_when_it_has_one() -> None:
    class Old:
        def sessions(self) -> list[Any]:
            return []

    assert crosscheck_source(Old()) is None
    w = WithCrosscheck(None)  # type: ignore[arg-type]
    assert crosscheck_source(w) == w.crosscheck_latest
    w.crosscheck = None  # SessionManager.crosscheck: None when the cross-check is off
    assert crosscheck_source(w) is None
    with SessionManager(None, None, SessionOptions(publish=False, crosscheck_every_s=0.0)) as m:
        assert crosscheck_source(m) is None


def test_feed_carries_the_latest_check_with_its_age(caplog: pytest.LogCaptureFixture) -> None:
    cfg, seq = scenario("r1", n_controls=120, particles=10)
    data = [m for m in stream(cfg, seq)[1:] if not isinstance(m, (GroundTruth, TrueMap))]
    with SessionManager(None, None, SessionOptions(publish=False)) as m:
        w = WithCrosscheck(m)
        with DashboardFeed(w, None, period_s=3600.0) as feed, DashboardFeed(m, None, period_s=3600.0) as plain:
            s = m.configure(cfg)
            for msg in data:
                assert s.submit(KIND[type(msg)], msg)
            assert s.wait_idle(WAIT)
            seen: dict = {}
            feed.sample(now=100.0)
            (f,), _ = feed.frames_since(seen)
            assert f["crosscheck_available"] is True and f["crosscheck"] is None  # no check yet

            w.reports["r1"] = report()
            feed.sample(now=101.0)
            (f,), _ = feed.frames_since(seen)
            cc = f["crosscheck"]
            assert cc == crosscheck_frame(w.reports["r1"], age_s=0.0, live_stamp_ns=s.pose().stamp_ns)
            assert cc["behind_s"] == max(s.pose().stamp_ns - 30 * 10**9, 0) / 1e9
            v = f["version"]

            feed.sample(now=105.0)  # the same check, nothing else new: no frame
            assert feed.frames_since(seen) == ([], [])
            w.reports["r1"] = report(index=1, stamp_ns=31 * 10**9, verdict="drifting")
            feed.sample(now=107.5)
            (f,), _ = feed.frames_since(seen)
            assert f["version"] > v and f["crosscheck"]["verdict"] == "drifting" and f["crosscheck"]["check_index"] == 1
            assert f["crosscheck"]["age_s"] == 0.0

            w.fail = True  # a failing lookup shows as no check, logged once, the frame still comes
            with caplog.at_level("ERROR", logger="service.dashboard_feed"):
                feed.sample(now=108.0)
                feed.sample(now=109.0)
            assert sum("could not be read" in r.getMessage() for r in caplog.records) == 1
            (f,), _ = feed.frames_since(seen)
            assert f["crosscheck"] is None and f["status"]["controls"] == seq.n_controls

            plain.sample(now=1.0)  # a manager without the method
            (f,), _ = plain.frames_since({})
            assert f["crosscheck"] is None and f["crosscheck_available"] is (crosscheck_source(m) is not None)


# ---------------------------------------------------------------------------------------------- browser
BROWSER = chromium_path()
try:
    import playwright.sync_api  # noqa: F401
    PLAYWRIGHT = True
except ImportError:
    PLAYWRIGHT = False


@pytest.fixture
def static_page() -> Iterator[str]:
    """The dashboard's files from the package on a plain loopback file server (``/`` is the page; the
    stream and the REST routes answer 404, so the page waits for frames the test hands it)."""

    class Handler(SimpleHTTPRequestHandler):
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, directory=str(STATIC_DIR), **kw)

        def translate_path(self, path: str) -> str:
            if path in ("/", ""):
                path = "/dashboard.html"
            elif path.startswith("/static/"):
                path = path[len("/static"):]
            else:
                path = "/no-such-file"
            return super().translate_path(path)

        def log_message(self, *a: Any) -> None:
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _robot_frame(cc: dict | None, available: bool = True) -> dict:
    status = {k: 0 for k in ("particles", "controls", "observations", "truth", "received", "pending", "rejected",
                             "dropped", "late", "diverged")}
    status.update(state="tracking", state_reason=None, estimator="sofastslam", default_config=False, recording=None,
                  closed=False, controls=240)
    return {"id": "cc1", "version": 1, "status": status,
            "pose": {"x": 1.0, "y": 2.0, "theta": 0.1, "stamp_ns": 32 * 10**9, "update_index": 5,
                     "ellipse": {"a": 0.5, "b": 0.2, "angle": 0.3}},
            "landmarks": [], "n_eff": 9.5, "particles": 10, "rmse_m": None, "rmse_epochs": 0, "has_truth": False,
            "true_landmarks": [], "track": {"reset": True, "points": [[0, 0], [1, 2]]},
            "truth_track": {"reset": True, "points": []}, "crosscheck_available": available, "crosscheck": cc}


@pytest.mark.skipif(BROWSER is None, reason="no Chromium installed (Debian: apt-get install -y chromium)")
@pytest.mark.skipif(not PLAYWRIGHT, reason="Playwright for Python is not installed (pip install playwright)")
def test_page_renders_the_verdict_and_figures(static_page: str, tmp_path: Path) -> None:
    r = report(verdict="drifting")
    cc = crosscheck_frame(r, age_s=4.0, live_stamp_ns=32 * 10**9)
    with chromium_page(BROWSER) as page:
        try:
            page.goto(static_page + "/")
            page.wait_for_function("() => typeof onRobot === 'function'")
            page.evaluate("f => onRobot(f)", _robot_frame(None, available=False))
            cell = page.locator('#robots tr[data-robot="cc1"] [data-col="crosscheck"]')
            assert cell.inner_text() == "cross-check off in this service"
            page.evaluate("f => onRobot(f)", _robot_frame(None))
            assert cell.inner_text() == "no GTSAM cross-check yet"

            page.evaluate("f => onRobot(f)", _robot_frame(cc))
            assert cell.get_attribute("data-verdict") == "drifting"
            assert cell.inner_text().startswith("drifting · 0.412 m vs smoother · ")
            assert cell.get_attribute("title") == r.reasons[0]
            box = page.locator("#crosscheck-cc1")
            assert box.locator(".verdict").inner_text() == "drifting"
            head = box.locator(".cc-head").inner_text()
            assert "cross-check #0" in head and "240 controls, 30 epochs" in head and "2 s of stream behind" in head
            rows = box.locator("table.cc-figures tbody tr")
            assert rows.count() == 4
            first = rows.nth(0)
            assert first.locator("td").nth(0).inner_text() == "filter vs GTSAM smoother"
            assert first.locator('[data-col="position_rmse_m"]').inner_text() == "0.412"
            assert first.locator('[data-col="heading_rmse_deg"]').inner_text() == "0.573"  # 0.01 rad
            assert first.locator('[data-col="landmarks_matched"]').inner_text() == "12"
            assert first.locator('[data-col="nees_mean"]').inner_text() == "2.9"
            assert rows.nth(3).locator('[data-col="heading_rmse_deg"]').inner_text() == "–"
            assert "why: " + r.reasons[0] in box.inner_text()
            # the age ticks on in the page between frames (an idle robot sends none)
            page.wait_for_function("() => /^[5-9]|^[1-9][0-9]/.test(document.querySelector('#crosscheck-cc1 .cc-age').textContent)",
                                   timeout=30_000)
            page.screenshot(path=str(tmp_path / "crosscheck.png"), full_page=True)
        except BaseException:
            page.screenshot(path=str(tmp_path / "crosscheck-failure.png"), full_page=True)
            print(f"screenshot: {tmp_path / 'crosscheck-failure.png'}")
            raise


@pytest.mark.skipif(BROWSER is None, reason="no Chromium installed (Debian: apt-get install -y chromium)")
@pytest.mark.skipif(not PLAYWRIGHT, reason="Playwright for Python is not installed (pip install playwright)")
def test_page_summarises_a_real_report(static_page: str, tmp_path: Path) -> None:
    """A job's report as `sofastslam evaluate` summarises it: the estimates against truth (headings in
    degrees) and the filter against the references, each cell the report's number to 4 figures."""
    from service.mcaplog import write_sequence
    from service.scoring import score_log

    cfg, seq = scenario("r1", n_controls=240, particles=10)
    log = tmp_path / "truth.mcap"
    write_sequence(log, cfg, seq)
    rep = json.loads(json.dumps(score_log(log, "sofastslam", 10, 1)))
    with chromium_page(BROWSER) as page:
        try:
            page.goto(static_page + "/")
            page.wait_for_function("() => typeof reportSummary === 'function'")
            page.evaluate("rep => document.getElementById('report-tables').replaceChildren(...reportSummary(rep))", rep)

            def cells(table: str) -> dict[str, list[str]]:
                rows = page.locator(f"#{table} tbody tr")
                out = {}
                for i in range(rows.count()):
                    tds = [t.strip() for t in rows.nth(i).locator("td").all_inner_texts()]
                    out[tds[0]] = tds[1:]
                return out

            def close(text: str, value: float | None) -> bool:
                if value is None:
                    return text == "–"
                return math.isclose(float(text), value, rel_tol=5e-4, abs_tol=1e-12)

            truth = cells("report-truth")
            assert list(truth) == ["filter", "batch smoother (GTSAM)", "causal iSAM2 (GTSAM)", "dead reckoning"]
            for label, key in [("filter", "filter_vs_truth"), ("batch smoother (GTSAM)", "reference_vs_truth"),
                               ("causal iSAM2 (GTSAM)", "causal_reference_vs_truth"), ("dead reckoning", "dead_reckoning_vs_truth")]:
                f = rep[key]
                want = [f.get("position_rmse_m"), None if f.get("heading_rmse_rad") is None else math.degrees(f["heading_rmse_rad"]),
                        f.get("final_position_error_m"), f.get("ate_aligned_rmse_m"), f.get("landmark_rmse_m"),
                        f.get("nees_pose_mean")]
                assert all(close(t, w) for t, w in zip(truth[label], want)), (label, truth[label], want)
            vs = cells("report-vs")
            fr = rep["filter_vs_reference"]
            assert close(vs["filter vs batch smoother"][0], fr["path_rmse_m"])
            assert close(vs["filter vs batch smoother"][2], abs(math.degrees(fr["final_pose_difference"]["dtheta_rad"])))
            assert close(vs["filter vs causal iSAM2"][0], rep["filter_vs_causal_reference"]["position_rmse_m"])
            assert f"M = 10 particles, seed 1; {seq.n_controls} controls" in page.inner_text("#report-tables .report-head")
        except BaseException:
            page.screenshot(path=str(tmp_path / "report-failure.png"), full_page=True)
            raise
