"""clients/real_data_oracles.py on constructed logs whose command errors are known."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from _odometry_logs import DT_NS, log, profile
from clients.real_data_oracles import (
    _causal_coefficients,
    _features,
    causal_calibration,
    causal_track,
    filter_against_oracle,
    in_sample_calibration,
    oracle_bounds,
    segment_bound,
)
from clients.real_data_odometry import oracle_track
from clients.real_data_oracles_run import in_sample_import
from estimators.angles import wrap


def _turns(n: int, seed: int) -> np.ndarray:
    return profile(n, np.random.default_rng(seed), rates=(0.0, 0.3, -0.3, 0.15))


def test_exact_commands_give_zero_error_in_every_oracle() -> None:
    w = _turns(15000, 0)
    o = oracle_bounds(log(w, w, epoch_every=400))
    for k in ("epoch", "in_sample", "in_sample_offset", "in_sample_split", "causal"):
        assert o[k]["heading_rmse_rad"] < 1e-9, k
        assert o[k]["position_rmse_m"] < 1e-9, k
    fit = o["in_sample"]["fit"]
    assert fit["extra_delay_s"] == 0.0
    assert fit["yaw_scale"] == pytest.approx(1.0, abs=1e-9) and fit["yaw_bias_radps"] == pytest.approx(0.0, abs=1e-9)
    assert fit["speed_scale"] == pytest.approx(1.0, abs=1e-9)
    assert o["segment"]["heading_rmse_rad"] < 1e-9 and o["segment_in_sample"]["heading_rmse_rad"] < 1e-9


def test_a_constant_scale_and_bias_are_recovered_in_sample() -> None:
    w = _turns(20000, 1)
    seq = log(w, 0.9 * w + 0.01, epoch_every=500, v_true=0.095)
    ins = in_sample_calibration(seq)
    f = ins["fit"]
    assert f["extra_delay_s"] == 0.0
    assert f["yaw_scale"] == pytest.approx(0.9, abs=1e-9)
    assert f["yaw_bias_radps"] == pytest.approx(0.01, abs=1e-9)
    assert f["speed_scale"] == pytest.approx(0.95, abs=1e-9)
    assert ins["heading_rmse_rad"] < 1e-9 and ins["position_rmse_m"] < 1e-9
    epoch = oracle_bounds(seq)["epoch"]
    assert epoch["heading_rmse_rad"] > 0.02  # the uncalibrated commands drift between the resets


def test_a_command_delay_is_recovered() -> None:
    w = _turns(15000, 2)
    late = np.concatenate((np.zeros(3), w[:-3]))  # the robot turns three controls (60 ms) after the command
    ins = in_sample_calibration(log(w, late, epoch_every=400))
    assert ins["fit"]["extra_delay_s"] == pytest.approx(3 * DT_NS * 1e-9)
    assert ins["heading_rmse_rad"] < 1e-9
    assert ins["fit"]["yaw_scale"] == pytest.approx(1.0, abs=1e-9)


def test_a_scale_per_turn_direction_needs_the_split_fit() -> None:
    w = _turns(20000, 3)
    seq = log(w, np.where(w > 0, 0.9, 1.1) * w, epoch_every=500)
    split = in_sample_calibration(seq, offset=True, split_turns=True)
    assert split["fit"]["yaw_scale_left"] == pytest.approx(0.9, abs=1e-9)
    assert split["fit"]["yaw_scale_right"] == pytest.approx(1.1, abs=1e-9)
    assert split["heading_std_rad"] < 1e-9
    assert in_sample_calibration(seq)["heading_rmse_rad"] > 0.005


def test_the_causal_fit_learns_a_bias_and_uses_only_the_past() -> None:
    w = _turns(30000, 4)
    w_true = 0.9 * w + 0.01
    seq = log(w, w_true, epoch_every=500)
    c = causal_calibration(seq)
    assert c["heading_rmse_rad"] < 0.3 * oracle_bounds(seq)["epoch"]["heading_rmse_rad"]
    f = _features(seq)
    bc = _causal_coefficients(f, np.asarray(seq.control_stamps_ns), float("inf"))
    np.testing.assert_allclose(bc[-1], [0.9, 0.01], atol=2e-3)  # learned by the end
    np.testing.assert_allclose(bc[0], [1.0, 0.0], atol=1e-12)  # the start has no past: the prior
    # truth changed after anchor k leaves the track up to the next anchor unchanged
    k = 20
    cut = int(f["anchor_idx"][k])
    truth = seq.truth_poses.copy()
    truth[cut + 2 :, 2] = wrap(truth[cut + 2 :, 2] + 0.3)  # truth rows are 0..N: row i+1 is after control i
    other = dataclasses.replace(seq, truth_poses=truth)
    fo = _features(other)
    bo = _causal_coefficients(fo, np.asarray(other.control_stamps_ns), float("inf"))
    np.testing.assert_array_equal(bo[: k + 1], bc[: k + 1])
    nxt = int(f["anchor_idx"][k + 1])
    t_other, t_seq = causal_track(other, bo, fo), causal_track(seq, bc, f)
    np.testing.assert_array_equal(t_other[: nxt - 1], t_seq[: nxt - 1])
    assert not np.allclose(bo[k + 2 :], bc[k + 2 :])  # what came after is used later
    assert np.abs(wrap(t_other[nxt:, 2] - t_seq[nxt:, 2])).max() > 0.1


def test_the_hindsight_bound_is_below_the_oracles_it_relaxes() -> None:
    rng = np.random.default_rng(5)
    w = _turns(20000, 5)
    w_true = 0.95 * w + 0.003 + np.repeat(rng.normal(0.0, 0.03, 20000 // 50), 50)
    seq = log(w, w_true, epoch_every=700)
    o = oracle_bounds(seq)
    assert 0 < o["segment"]["heading_rmse_rad"] < o["epoch"]["heading_rmse_rad"]
    assert 0 < o["segment_in_sample"]["heading_rmse_rad"] <= o["segment"]["heading_rmse_rad"]
    assert o["segment_in_sample"]["heading_rmse_rad"] < o["in_sample"]["heading_rmse_rad"]
    assert o["in_sample"]["heading_rmse_rad"] < o["epoch"]["heading_rmse_rad"]
    assert o["in_sample_split"]["heading_std_rad"] <= o["in_sample_offset"]["heading_std_rad"] + 1e-12
    assert o["in_sample_offset"]["heading_std_rad"] <= o["in_sample"]["heading_std_rad"] + 1e-12
    assert segment_bound(seq, calibrate=False)["heading_rmse_rad"] == o["segment"]["heading_rmse_rad"]


def test_a_filter_split_against_the_oracle_adds_up() -> None:
    rng = np.random.default_rng(6)
    w = _turns(15000, 6)
    seq = log(w, 0.93 * w + np.repeat(rng.normal(0.0, 0.02, 15000 // 50), 50), epoch_every=600)
    orc = oracle_track(seq)
    f = _features(seq)
    offsets = rng.normal(0.0, 0.05, f["anchor_idx"].size)  # a track that follows the commands, off by a constant per gap
    poses = orc.copy()
    poses[:, 2] = wrap(orc[:, 2] + offsets[f["j"]])
    d = filter_against_oracle(seq, poses)
    assert d["eps_gap_drift_rms_rad"] < 1e-12
    assert d["filter_var_rad2"] == pytest.approx(d["oracle_var_rad2"] + d["bracket_rad2"], rel=1e-9)
    assert d["filter"]["heading_std_rad"] ** 2 == pytest.approx(d["filter_var_rad2"], rel=1e-9)
    assert d["eps_var_rad2"] == pytest.approx(np.var(offsets[f["j"]]), rel=1e-9)
    same = filter_against_oracle(seq, orc)
    assert same["bracket_rad2"] == 0.0 and same["eps_var_rad2"] == 0.0
    with pytest.raises(ValueError, match="shape"):
        filter_against_oracle(seq, orc[:-1])


def test_in_sample_import_composes_the_calibrations() -> None:
    base = {"command_calibration": (0.924, 0.947, -0.00228), "control_noise": (0.03, 0.05)}
    fit = {"speed_scale": 1.02, "yaw_scale": 0.93, "yaw_bias_radps": 0.001, "extra_delay_s": 0.1}
    kw = in_sample_import(base, fit)
    a, b, c = kw["command_calibration"]
    omega = np.array([-0.3, 0.0, 0.2])
    np.testing.assert_allclose(b * omega + c, 0.93 * (0.947 * omega - 0.00228) + 0.001, atol=1e-5)
    assert a == pytest.approx(0.924 * 1.02, abs=1e-5)
    assert kw["command_delay_s"] == pytest.approx(0.32) and kw["control_noise"] == (0.03, 0.05)


def test_the_section_renders_every_robot_and_replaces_itself(tmp_path) -> None:  # noqa: ANN001
    from clients.real_data_oracles_run import BEGIN, END, oracles_section, seed_row, write_section
    from clients.real_data_page6 import BEGIN as D6_BEGIN
    from clients.real_data_page6 import END as D6_END

    w = _turns(8000, 7)
    seq = log(w, 0.9 * w, epoch_every=400)
    orc = oracle_track(seq)
    row = seed_row(0, filter_against_oracle(seq, orc))
    res = {"variant": "straight", "import": {}, "particles": 100,
           "robots": {"3": {"oracles": oracle_bounds(seq), "filters": {"sofastslam": {"seeds": [row]}}}}}
    lines = oracles_section(res, "python -m clients.real_data_oracles_run --robots 3")
    assert lines[0] == BEGIN and lines[-1] == END
    text = "\n".join(lines)
    assert "| 3 | 0.0" in text and "| 3 | SOFastSLAM | " in text
    assert "best constant oracle is below 0.1 rad: 3." in text  # a 10 % under-turn is calibrated away
    page = tmp_path / "real-data.md"
    page.write_text(f"# Real data\n\n{D6_BEGIN}\nsix\n{D6_END}\n\n## Victoria Park\n")
    write_section(page, lines)
    first = page.read_text()
    assert first.index(D6_END) < first.index(BEGIN) < first.index(END) < first.index("## Victoria Park")
    write_section(page, lines)
    assert page.read_text() == first


def test_render_rewrites_the_section_from_a_saved_run(tmp_path) -> None:  # noqa: ANN001
    import json

    from clients.real_data_oracles_run import BEGIN, main

    w = _turns(6000, 8)
    seq = log(w, 0.95 * w, epoch_every=300)
    res = {"variant": "straight", "import": {}, "particles": 100, "command": "python -m clients.real_data_oracles_run X",
           "environment": {"commit": "abc1234", "date_utc": "today", "load_average_1min_at_start": 0.5},
           "robots": {"2": {"oracles": oracle_bounds(seq)}}}
    saved, page = tmp_path / "o.json", tmp_path / "page.md"
    saved.write_text(json.dumps(res))
    page.write_text("# Real data\n")
    assert main(["--render", str(saved), "--page", str(page)]) == 0
    text = page.read_text()
    assert BEGIN in text and "`python -m clients.real_data_oracles_run X` (commit `abc1234`" in text
    assert "| 2 | " in text and "The filters against" not in text  # no filter runs saved, no filter table


def test_a_full_page_rewrite_keeps_the_oracles_section(tmp_path: Path) -> None:
    """``real-data``'s ``write_page`` rewrites the whole page: the oracles' section (written by another command) is
    put back, once, with its text unchanged; a page that never had one gets none."""
    from clients.real_data_oracles_run import BEGIN, END
    from clients.real_data_page import _keep_oracles_section

    page = tmp_path / "real-data.md"
    section = f"{BEGIN}\n### oracles\n\n| a | b |\n{END}"
    old = f"# Real data\n\nbefore\n\n{section}\n\nafter\n"
    page.write_text("# Real data\n\nthe rewritten page\n")
    _keep_oracles_section(page, old)
    text = page.read_text()
    assert text.count(BEGIN) == 1 and section in text and text.startswith("# Real data\n\nthe rewritten page")
    page.write_text("# Real data\n\nno section\n")
    _keep_oracles_section(page, "# Real data\n")
    assert page.read_text() == "# Real data\n\nno section\n"
