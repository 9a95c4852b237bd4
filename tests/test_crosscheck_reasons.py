"""The verdict's reasons name each figure with its unit and its threshold (service/crosscheck.py, docs/crosscheck.md)."""

from __future__ import annotations

from scipy.stats import chi2

from service.crosscheck import verdict


def test_a_consistent_verdict_gives_each_figure_against_its_threshold() -> None:
    figures = {"poses": 100, "position_m": 1.01, "heading_rad": 0.0128, "map_extent_m": 200.0,
               "chi2_ratio": 1.03, "chi2_dof": 858, "nees": 0.588}
    name, reasons = verdict(figures)
    bound = chi2.ppf(0.99, 858) / 858
    assert name == "consistent" and reasons == [
        "every figure within its drifting threshold: heading RMSE against the smoother 0.0128 rad <= 0.15 rad; "
        "position RMSE against the smoother (map extent 200 m) 1.01 m <= 15 m; "
        f"smoother's graph error per degree of freedom (dof 858) 1.03 <= {bound:.3g}; pose NEES 0.588 (reported only)"
    ]


def test_a_drifting_verdict_names_the_rule_that_fired() -> None:
    name, reasons = verdict({"poses": 100, "position_m": 20.0, "heading_rad": 0.01, "map_extent_m": 200.0})
    assert name == "drifting"
    assert reasons == ["position RMSE against the smoother (map extent 200 m) 20 m > 15 m (position: drifting)"]
