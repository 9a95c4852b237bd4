"""The live cross-check's outputs through the service (docs/crosscheck-live.md): ``GET`` and ``POST
/v1/robots/{id}/crosscheck`` (documented in the OpenAPI), Zenoh ``sofastslam/slam/<id>/reference/pose``
and ``.../crosscheck``, the status fields; and the answers when the cross-check is off."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from clients.simulator import SimConfig, simulate
from service.api import create_app
from service.mcaplog import messages_from_sequence
from service.messages import Control, GroundTruth, Observations, TrueMap
from service.messages_crosscheck import CrosscheckReport, ReferencePose
from service.options import SessionOptions
from service_helpers import COLD_START_S, api_config, wait_for

KIND = {Control: "control", Observations: "observations", GroundTruth: "truth", TrueMap: "truth_map"}


def _session(c: TestClient, n: int = 800) -> Any:
    cfg, seq = simulate(SimConfig(seed=7))
    msgs = list(messages_from_sequence(cfg, seq))[1:n]
    s = c.app.state.services.live.manager.configure(cfg.model_copy(update={"particles": 20, "seed": 1}))
    for msg in msgs:
        assert s.submit(KIND[type(msg)], msg)
    assert s.wait_idle(COLD_START_S)
    return s


def test_routes_zenoh_and_status(tmp_path: Path) -> None:
    opts = SessionOptions(crosscheck_every_s=3600.0, crosscheck_cpu=1.0, map_period_s=0.05)
    got: dict[str, list[bytes]] = {"reference/pose": [], "crosscheck": []}
    lock = threading.Lock()

    def on(sample: Any) -> None:
        key = str(sample.key_expr).split("/", 3)[3]
        with lock:
            got.setdefault(key, []).append(bytes(sample.payload.to_bytes()))

    with TestClient(create_app(api_config(tmp_path / "data", session_options=opts))) as c:
        zs = c.app.state.services.live.zenoh
        subs = [zs.declare_subscriber(f"sofastslam/slam/sim/{k}", on) for k in ("reference/pose", "crosscheck")]
        s = _session(c)
        r = c.get("/v1/robots/sim/crosscheck")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["enabled"] is True and body["every_s"] == 3600.0 and body["latest"] is None
        wait_for(lambda: s._pub_map_index == s._update_index, COLD_START_S, "the last update in a recorded map")
        r = c.post("/v1/robots/sim/crosscheck")
        assert r.status_code == 202, r.text
        wait_for(lambda: c.get("/v1/robots/sim/crosscheck").json()["latest"] is not None, COLD_START_S, "the report")
        body = c.get("/v1/robots/sim/crosscheck").json()
        latest = CrosscheckReport.model_validate(body["latest"])
        assert body["history"] == [body["latest"]] and body["verdict"] == latest.verdict
        assert body["counters"]["checks_run"] == 1 and body["counters"]["checks_requested"] == 1
        # the reference runs in its own process, beside the check: its pose may come after the report
        n_epochs = s.status().observations_processed

        def reference() -> dict[str, Any] | None:
            r = c.get("/v1/robots/sim/crosscheck").json()["reference"]
            return r if r is not None and r["epochs"] == n_epochs else None

        wait_for(reference, COLD_START_S, "the reference pose of every epoch")
        ref = ReferencePose.model_validate(reference())
        assert ref.epochs == n_epochs
        st = c.get("/v1/robots/sim/status").json()
        assert st["crosscheck_verdict"] == latest.verdict and st["crosscheck_checks"] == 1
        assert st["crosscheck_stamp_ns"] == latest.stamp_ns
        wait_for(lambda: got["crosscheck"], COLD_START_S, "the report on Zenoh")
        with lock:
            assert CrosscheckReport.model_validate_json(got["crosscheck"][-1]) == latest
            assert ReferencePose.model_validate_json(got["reference/pose"][-1]) == ref
        assert c.get("/v1/robots/nobody/crosscheck").status_code == 404
        assert c.post("/v1/robots/nobody/crosscheck").status_code == 404
        paths = c.get("/openapi.json").json()["paths"]
        assert {"get", "post"} <= set(paths["/v1/robots/{robot_id}/crosscheck"])
        assert {"202", "401", "404", "409", "422"} <= set(paths["/v1/robots/{robot_id}/crosscheck"]["post"]["responses"])
        for sub in subs:
            sub.undeclare()


def test_off(tmp_path: Path) -> None:
    with TestClient(create_app(api_config(tmp_path / "data"))) as c:  # SessionOptions() default: off
        assert c.app.state.services.live.manager.crosscheck is None
        _session(c, n=50)
        body = c.get("/v1/robots/sim/crosscheck").json()
        assert body["enabled"] is False and body["latest"] is None and body["history"] == []
        r = c.post("/v1/robots/sim/crosscheck")
        assert r.status_code == 409 and "--crosscheck-every" in r.json()["detail"]
        assert c.app.state.services.live.manager.crosscheck_latest("sim") is None
