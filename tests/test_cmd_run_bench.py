"""``sofastslam run`` and ``sofastslam bench`` end to end on a short simulated log."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from clients.simulator import SimConfig, simulate
from estimators.base import FilterConfig, make_estimator
from estimators.runner import position_rmse, run_sequence, truth_positions_at
from service.mcaplog import write_sequence


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    cfg, seq = simulate(SimConfig(loops=1, seed=4))
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    write_sequence(path, cfg, seq)
    return path, seq


def test_run_json_matches_a_direct_run(short_log, capsys: pytest.CaptureFixture[str]) -> None:
    path, seq = short_log
    assert main(["run", str(path), "--estimator", "sofastslam", "--particles", "10", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("position_rmse_m", "final_position_error_m", "wall_time_s", "n_controls", "n_epochs"):
        assert k in out
    assert out["n_controls"] == seq.n_controls and out["wall_time_s"] > 0
    est = make_estimator("sofastslam", FilterConfig.from_sequence(seq, particles=10), np.random.default_rng(3))
    rmse, final = position_rmse(run_sequence(est, seq).mean_poses, seq)
    assert math.isclose(out["position_rmse_m"], rmse, rel_tol=1e-9)
    assert math.isclose(out["final_position_error_m"], final, rel_tol=1e-9)


def test_run_text_and_bad_args(short_log, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = short_log
    assert main(["run", str(path), "--particles", "5"]) == 0
    text = capsys.readouterr().out
    assert "position RMSE" in text and "wall time" in text
    # the same units as every command (docs/cli.md): heading RMSE in degrees, 3-4 significant figures
    assert re.search(r"^heading RMSE\s+\d+(\.\d{1,2})? deg$", text, re.M), text
    assert " rad" not in text and not re.search(r"\d\.\d{6,}", text)
    assert main(["run", str(path), "--particles", "0"]) == 2


def test_truth_positions_at_interpolates(short_log) -> None:
    _, seq = short_log
    st = seq.truth_stamps_ns
    mid = (st[:-1] + st[1:]) // 2
    got = truth_positions_at(seq, mid[:5])
    np.testing.assert_allclose(got, 0.5 * (seq.truth_poses[:5, :2] + seq.truth_poses[1:6, :2]), atol=1e-9)
    assert np.all(np.isnan(truth_positions_at(seq, np.array([st[0] - 1]))))


def test_bench_one_setting(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--estimators", "sofastslam", "--particles", "5", "--loops", "1", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 1
    r = rows[0]
    assert r["estimator"] == "sofastslam" and r["particles"] == 5 and r["n_controls"] == 8779
    assert r["wall_time_s"] > 0 and r["real_time_factor"] == pytest.approx(r["simulated_s"] / r["wall_time_s"])
    assert r["peak_rss_mib"] > 10 and math.isfinite(r["position_rmse_m"])


def test_bench_log_errors_are_one_line_before_any_worker(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """``bench --log FILE`` of a bad file: one error line naming the file and what was expected, exit 2,
    and no worker started (the error used to show only inside a table row)."""
    import clients.cmd_bench as cmd_bench
    from service.mcaplog import LogWriter
    from service.messages import RunConfig

    started: list[object] = []
    monkeypatch.setattr(cmd_bench, "_worker", lambda spec, timeout: started.append(spec) or {**spec, "error": "x"})
    text = tmp_path / "notes.mcap"
    text.write_text("not an MCAP file\n")
    folder = tmp_path / "folder.mcap"
    folder.mkdir()
    bare = tmp_path / "config-only.mcap"
    with LogWriter(bare) as w:
        w.write(RunConfig(robot_id="r"))
    cases = {
        text: "expected the MCAP magic 894d434150300d0a, got 6e6f7420616e204d",
        tmp_path / "missing.mcap": "no such file; expected an MCAP log",
        folder: "a folder; expected an MCAP log (a file)",
        bare: "the log has no /control messages; expected at least one control to bench an estimator on",
    }
    for path, expected in cases.items():
        assert main(["bench", "--log", str(path), "--estimators", "sofastslam", "-M", "5"]) == 2
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith(f"sofastslam bench: error: {path}: ") and expected in lines[0], lines[0]
    assert started == []
