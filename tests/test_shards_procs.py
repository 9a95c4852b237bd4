"""``sofastslam serve --shards 2`` as processes (docs/fleet.md "Shards"): robots published by a Zenoh
*peer* (as ``replay``/``simulate --publish`` connect) reach the shards through the parent's router;
each robot runs on the shard its hash names and its estimate equals the offline run of its stream; the
parent's REST reads every robot, sums the accounting, serves recordings; a SIGKILLed shard leaves its
robots orphaned while the other shard keeps taking robots; SIGTERM leaves every recording readable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np

from _fleet import COLD
from _live import offline, scenario, stream
from clients.publish import publish_messages
from clients.publish_args import open_client_session
from service.fleet_keys import shard_of
from service.mcap_snapshot import is_finished
from service.mcaplog import read_log
from service.zenoh_config import free_endpoint, free_port
from service_helpers import wait_for

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ["alpha", "beta", "r4", "r0"]  # crc32 % 2: 0, 1, 0, 1


def _shard_pids(parent: int) -> dict[int, int]:
    """shard index -> pid of the serve process's shard children."""
    out = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            ppid = (p / "stat").read_text().rsplit(")", 1)[1].split()[1]
            cmd = (p / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if ppid == str(parent) and b"service.shard_proc" in cmd:
            out[int(cmd[cmd.index(b"--index") + 1])] = int(p.name)
    return out


def _estimate(pose: dict) -> dict:
    """A pose answer without the fields that depend on wall-clock timing (the covariance is refreshed
    periodically, the state names wall-time gaps): what must equal between two runs of one stream."""
    return {k: v for k, v in pose.items() if k not in ("covariance", "covariance_stamp_ns", "state")}


def _single_process(runs: dict) -> dict[str, tuple[dict, dict]]:
    """Each robot's final pose and map in one in-process service (a manager and its ingest, no Zenoh)."""
    from _live import CHANNEL
    from service.ingest import Ingest
    from service.manager import SessionManager
    from service.options import SessionOptions

    mgr = SessionManager(None, None, SessionOptions(record=False, publish=False))
    try:
        ing = Ingest(None, mgr)
        for rid, (cfg, seq) in runs.items():
            for m in stream(cfg, seq):
                ing.handle(f"sofastslam/robots/{rid}/{CHANNEL.get(type(m), 'config')}", m.to_json())
        assert ing.wait_idle(COLD) and mgr.wait_idle(COLD) and ing.wait_idle(COLD)
        out = {rid: (mgr.get(rid).pose().model_dump(mode="json"), mgr.get(rid).map().model_dump(mode="json"))
               for rid in runs}
        ing.close()
        return out
    finally:
        mgr.close()


def test_two_shards_behind_one_service(tmp_path: Path) -> None:
    port, ep = free_port(), free_endpoint()
    data = tmp_path / "data"
    log = tmp_path / "serve.log"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "clients.cli", "serve", "--shards", "2", "--instance", "t",
                                 "--http", f"127.0.0.1:{port}", "--zenoh-listen", ep, "--data-dir", str(data),
                                 "--crosscheck-every", "0", "--log-level", "info"],
                                stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"

    def get(path: str) -> httpx.Response:
        return httpx.get(f"{url}{path}", timeout=10.0)

    try:
        def up() -> bool:
            assert proc.poll() is None, f"serve exited with {proc.returncode}: {log.read_text()[-3000:]}"
            try:
                return get("/healthz").status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, COLD, "serve --shards 2 up", interval_s=0.2)
        runs = {rid: scenario(rid, seed=i, n_controls=160, particles=10) for i, rid in enumerate(ROBOTS)}
        sent = 0
        with open_client_session([ep]) as zs:  # a peer session, as replay and simulate --publish open
            for rid, (cfg, seq) in runs.items():
                msgs = stream(cfg, seq)
                publish_messages(zs, msgs, robot_id=rid, rate=0, wait=True, wait_timeout=COLD)
                sent += len(msgs) - 1

        listing = get("/v1/robots").json()
        owners = {r["id"]: r["owner"] for r in listing["robots"]}
        assert owners == {rid: f"t-s{shard_of(rid, 2)}" for rid in ROBOTS}
        assert listing["instances"] == {"t": ["shards=2"], "t-s0": ["crc32=0%2"], "t-s1": ["crc32=1%2"]}
        assert get("/healthz").json()["robots"] == len(ROBOTS)
        single = _single_process(runs)
        for rid, (cfg, seq) in runs.items():
            pose = get(f"/v1/robots/{rid}/pose")
            assert pose.status_code == 200 and pose.headers["X-Sofastslam-Owner"] == owners[rid]
            p = pose.json()
            assert (p["controls_processed"], p["observations_processed"]) == (seq.n_controls, seq.n_epochs)
            assert _estimate(p) == _estimate(single[rid][0])  # the same estimate as in one process, bit for bit
            # the map's last answer goes out at the next map period after the final update: wait for it
            wait_for(lambda: get(f"/v1/robots/{rid}/map").json() == single[rid][1] or None, COLD, f"{rid}'s final map")
            np.testing.assert_allclose([p["x"], p["y"], p["theta"]], offline(cfg, seq).pose, rtol=0, atol=1e-12)
            assert get(f"/v1/robots/{rid}/trajectory").status_code == 200
            assert get(f"/v1/robots/{rid}/status").json()["rejected"] == {}

        # every message the robots sent (configs included) counted once over both shards
        acc = get("/v1/ingest").json()["accounting"]
        assert acc["handled"] == sum(v for k, v in acc.items() if k != "handled")
        configs = acc.get("ingest:configs", 0)
        assert acc["handled"] == sent + configs and configs >= len(ROBOTS)
        assert not any(k.startswith(("rejected", "dropped", "ingest:rejected")) for k in acc)

        rec = httpx.get(f"{url}/v1/robots/beta/recording", timeout=60.0)
        assert rec.status_code == 200
        (tmp_path / "beta.mcap").write_bytes(rec.content)
        assert len(read_log(tmp_path / "beta.mcap").controls) == runs["beta"][1].n_controls

        # a shard killed: its robots orphaned, the other shard still takes robots
        pids = _shard_pids(proc.pid)
        assert sorted(pids) == [0, 1]
        os.kill(pids[0], signal.SIGKILL)

        def orphaned() -> set[str] | None:
            got = {o["id"]: o["last_owner"] for o in get("/v1/robots").json()["orphaned"]}
            return set(got) if got == {"alpha": "t-s0", "r4": "t-s0"} else None

        wait_for(orphaned, 10.0, "shard 0's robots orphaned")
        assert get("/v1/robots/alpha/pose").status_code == 404
        assert get("/v1/robots/beta/pose").status_code == 200
        cfg, seq = scenario("r1", seed=7, n_controls=80, particles=10)  # crc32('r1') % 2 == 1
        with open_client_session([ep]) as zs:
            publish_messages(zs, stream(cfg, seq), robot_id="r1", rate=0, wait=True, wait_timeout=COLD)
        p = get("/v1/robots/r1/pose").json()
        assert _estimate(p) == _estimate(_single_process({"r1": (cfg, seq)})["r1"][0])
        assert proc.poll() is None and "shard 0 (pid" in log.read_text()  # the death is logged
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    # SIGTERM finished every recording (the killed shard's writer finished its files on its own)
    files = sorted((data / "recordings").glob("*.mcap"))
    assert {f.name.rsplit("-", 1)[0] for f in files} == {*ROBOTS, "r1"}
    for f in files:
        with open(f, "rb") as fh:
            assert is_finished(fh), f
        read_log(f, recover=False)
    assert _shard_pids(proc.pid) == {}
