"""service.crosscheck: a check over a prefix equals score over the prefix's log (one code path), reads a
session's recording, and its verdict follows the documented thresholds (docs/crosscheck.md)."""

from __future__ import annotations

import math

import pytest
from scipy.stats import chi2

from _crosscheck_core import feed
from clients.simulator import SimConfig, simulate
from reference.isam_stream import IsamStream, StreamModel
from service.crosscheck import DEFAULT_THRESHOLDS, check_prefix, check_recording, prefix_sequence, verdict
from service.crosscheck_inputs import read_recording, run_filter_track
from service.mcaplog import LogWriter, messages_from_sequence, read_sequence, write_sequence
from service.messages import Control, MapEstimate, Observations, PoseEstimate, schema_bytes
from service.messages_crosscheck import CrosscheckReport
from service.scoring import score_log

TOL = 1e-9
PARTICLES = 30
SEED = 5
SECTION_KEYS = {
    "position_rmse_m": "position_rmse_m", "heading_rmse_rad": "heading_rmse_rad",
    "final_position_error_m": "final_position_error_m", "landmark_rmse_m": "landmark_rmse_m",
    "nees_mean": "nees_pose_mean", "nees_count": "nees_pose_count", "poses": "pairs",
}


def _same_section(figures, section: dict) -> None:  # noqa: ANN001
    for ours, theirs in SECTION_KEYS.items():
        a, b = getattr(figures, ours), section[theirs]
        assert (a is None) == (b is None), ours
        if a is not None:
            assert a == pytest.approx(b, rel=0, abs=TOL), ours


def _same_as_score(rep: CrosscheckReport, report: dict) -> None:
    _same_section(rep.smoother_vs_truth, report["reference_vs_truth"])
    _same_section(rep.reference_vs_truth, report["causal_reference_vs_truth"])
    assert rep.smoother_final_error == pytest.approx(report["smoother"]["final_error"], rel=0, abs=TOL)
    assert rep.smoother_start_used == report["smoother"]["start_used"]
    assert rep.smoother_keyframes == report["smoother"]["keyframes"]
    assert rep.filter_vs_reference.position_rmse_m == pytest.approx(
        report["filter_vs_causal_reference"]["position_rmse_m"], rel=0, abs=TOL)
    assert rep.filter_vs_smoother.landmark_rmse_m == pytest.approx(
        report["filter_vs_reference"]["landmark_rmse_m"], rel=0, abs=TOL)


@pytest.mark.parametrize("ids", [True, False])
def test_check_prefix_gives_scores_smoother_figures_over_the_prefix_log(ids: bool, tmp_path) -> None:
    cfg, seq = simulate(SimConfig(seed=3, loops=1, ids=ids))
    path = tmp_path / "prefix.mcap"
    write_sequence(path, cfg, prefix_sequence(seq, int(seq.epoch_stamps_ns[200])))  # the first 40 s
    report = score_log(path, "sofastslam", PARTICLES, SEED)
    prefix = read_sequence(path)
    track, final = run_filter_track(prefix, "sofastslam", PARTICLES, SEED)
    rep = check_prefix(prefix, track, robot_id="r1", final=final)
    _same_as_score(rep, report)
    assert rep.epochs == 201 and rep.controls == prefix.n_controls and rep.stamp_ns == int(seq.epoch_stamps_ns[200])
    assert rep.filter_vs_smoother.poses == prefix.n_controls + prefix.n_epochs  # every update compared
    assert rep.filter_vs_smoother.nees_count == prefix.n_epochs
    assert CrosscheckReport.model_validate_json(rep.to_json()) == rep


def test_the_streams_snapshot_gives_the_same_check_as_the_offline_pass() -> None:
    _cfg, seq = simulate(SimConfig(seed=2, loops=1))
    prefix = prefix_sequence(seq, int(seq.epoch_stamps_ns[120]))
    track, final = run_filter_track(prefix, "sofastslam", PARTICLES, SEED)
    snap = feed(IsamStream(StreamModel.from_sequence(prefix)), prefix, {prefix.n_epochs - 1})[prefix.n_epochs - 1]
    a = check_prefix(prefix, track, robot_id="r1", final=final)
    b = check_prefix(prefix, track, robot_id="r1", final=final, causal=snap)
    skip = {"duration_s", "cpu_s"}
    assert a.model_dump(exclude=skip) == b.model_dump(exclude=skip)


def _fake_recording(path, cfg, seq, track, final, cut_epoch: int) -> int:  # noqa: ANN001
    """A session's recording: inputs in stream order, a PoseEstimate after each, a map every 40 epochs and at
    ``cut_epoch`` (with the final map), then more inputs (after the last map: outside the check)."""
    w = LogWriter(path)
    w.add_channel("/slam/estimate", "sofastslam.PoseEstimate", schema_bytes(PoseEstimate))
    w.add_channel("/slam/map", "sofastslam.MapEstimate", schema_bytes(MapEstimate))
    ui = epoch = 0
    cut_stamp = -1
    for msg in messages_from_sequence(cfg, seq):
        w.write(msg)
        if not isinstance(msg, (Control, Observations)):
            continue
        x, y, th = (float(v) for v in track.poses[ui])
        ui += 1
        trig = "control" if isinstance(msg, Control) else "observations"
        pe = PoseEstimate(robot_id=cfg.robot_id, stamp_ns=msg.stamp_ns, update_index=ui, trigger=trig, x=x, y=y, theta=th)
        w.write_raw("/slam/estimate", msg.stamp_ns, pe.to_json())
        if isinstance(msg, Observations):
            if epoch <= cut_epoch and (epoch % 40 == 0 or epoch == cut_epoch):
                last = epoch == cut_epoch
                mx, my, mth = (float(v) for v in track.moment_poses[epoch])
                lms = [{"id": int(i), "x": float(a), "y": float(b), "covariance": [float(c) for c in cv.reshape(4)]}
                       for i, (a, b), cv in zip(final.landmark_ids, final.landmarks, final.landmark_covs)] if last else []
                m = MapEstimate.model_validate({
                    "robot_id": cfg.robot_id, "stamp_ns": msg.stamp_ns, "update_index": ui, "x": mx, "y": my,
                    "theta": mth, "covariance": [float(c) for c in track.moment_covs[epoch].reshape(9)],
                    "n_eff": 10.0, "particles": PARTICLES, "landmarks": lms})
                w.write_raw("/slam/map", msg.stamp_ns, m.to_json())
                if last:
                    cut_stamp = msg.stamp_ns
            epoch += 1
    w.close()
    return cut_stamp


def test_check_recording_reads_a_session_recording_cut_at_its_last_map(tmp_path) -> None:
    cfg, seq = simulate(SimConfig(seed=4, loops=1))
    cfg = cfg.model_copy(update={"particles": PARTICLES, "seed": SEED})
    cut = 150
    full = prefix_sequence(seq, int(seq.epoch_stamps_ns[cut + 30]))
    track, _ = run_filter_track(full, "sofastslam", PARTICLES, SEED)
    prefix = prefix_sequence(seq, int(seq.epoch_stamps_ns[cut]))
    _t, final = run_filter_track(prefix, "sofastslam", PARTICLES, SEED)
    rec_path = tmp_path / "r1-recording.mcap"
    cut_stamp = _fake_recording(rec_path, cfg, full, track, final, cut)
    rec = read_recording([rec_path])
    assert rec.maps[-1].stamp_ns == cut_stamp and len(rec.log.observations) == cut + 1
    assert len(rec.estimates) == prefix.n_controls + prefix.n_epochs
    rep = check_recording([rec_path], check_index=3)
    assert rep.robot_id == cfg.robot_id and rep.check_index == 3 and rep.stamp_ns == cut_stamp
    log_path = tmp_path / "prefix.mcap"
    write_sequence(log_path, cfg, prefix)
    _same_as_score(rep, score_log(log_path, "sofastslam", PARTICLES, SEED))
    assert rep.filter_vs_smoother.landmarks_matched == len(final.landmark_ids)
    with pytest.raises(ValueError, match="no /slam/map"):
        empty = tmp_path / "empty.mcap"
        write_sequence(empty, cfg, prefix)
        check_recording([empty])


def test_verdict_follows_the_thresholds_and_says_which_decided() -> None:
    t = DEFAULT_THRESHOLDS
    ok = {"nees": 1.0, "position_m": 0.5, "heading_rad": 0.01, "poses": 100, "map_extent_m": 200.0,
          "chi2_ratio": 1.0, "chi2_dof": 5000}
    v, reasons = verdict(ok)
    assert v == "consistent" and "within" in reasons[0]
    drift = {**ok, "position_m": t["position_drifting_frac"] * 200.0 * 1.01}
    v, reasons = verdict(drift)
    assert v == "drifting" and len(reasons) == 1 and "position: drifting" in reasons[0]
    assert f"{drift['position_m']:.3g} m" in reasons[0]
    worst = {**drift, "heading_rad": t["heading_diverged_rad"] * 2, "nees": 1e20}
    v, reasons = verdict(worst)
    assert v == "diverged" and len(reasons) == 2 and any("heading: diverged" in r for r in reasons)
    assert verdict({**ok, "nees": 1e20})[0] == "consistent"  # the NEES is shown, never decides
    assert verdict({**worst, "poses": t["min_poses"] - 1})[0] == "consistent"  # too little to judge
    assert verdict({**ok, "nees": None})[0] == "consistent"  # a missing figure decides nothing
    assert verdict(drift, {"position_drifting_frac": math.inf})[0] == "consistent"  # thresholds are parameters
    # the graph's chi2 bound: chi2.ppf(p, dof) / dof
    bound = chi2.ppf(t["chi2_p"], 5000) / 5000
    assert verdict({**ok, "chi2_ratio": bound * 0.999})[0] == "consistent"
    v, reasons = verdict({**ok, "chi2_ratio": bound * 1.001})
    assert v == "drifting" and "dof 5000" in reasons[0]
    assert verdict({**ok, "chi2_ratio": None})[0] == "consistent"  # not judged (Huber loss)


def test_messages_are_strict_and_symmetric() -> None:
    from service.messages import MessageError
    from service.messages_crosscheck import CROSSCHECK_SCHEMA_NAMES, CrosscheckFigures, ReferencePose

    pose = ReferencePose(robot_id="r1", stamp_ns=5, x=1.0, y=2.0, theta=0.1, covariance=[0.0] * 9, keyframes=2,
                         controls=3)
    assert ReferencePose.from_json(pose.to_json()) == pose
    with pytest.raises(MessageError) as err:
        ReferencePose.from_json(pose.to_json().replace(b'"x":1.0', b'"x":NaN'))
    assert err.value.reason in ("non_finite", "malformed_json")
    with pytest.raises(MessageError, match="Extra inputs"):
        CrosscheckFigures.from_json(b'{"poses": 1, "rmse": 2.0}')
    with pytest.raises(MessageError):
        ReferencePose.from_json(pose.to_json().replace(b'"keyframes":2', b'"keyframes":-1'))
    schema = CrosscheckReport.json_schema()
    assert {"verdict", "reasons", "filter_vs_smoother", "thresholds"} <= set(schema["properties"])
    assert set(schema_bytes(m) and n for m, n in CROSSCHECK_SCHEMA_NAMES.items()) == {
        "sofastslam.ReferencePose", "sofastslam.CrosscheckReport"}
