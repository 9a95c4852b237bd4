"""SOFastSLAM on real data: the first 3 minutes of UTIAS MRCLAM Dataset 1, robot 1.

Needs the dataset (``../shared/datasets/utias_mrclam_dataset1`` next to the repository, or the folder
in ``SOFASTSLAM_MRCLAM1``); skipped without it. Bounds (measured over seeds 0-7 when written: map
vs Vicon 0.17-0.26 m RMSE, vs the smoother 0.05-0.19 m, smoother vs Vicon 0.22 m):

- the filter's map, SE(2)-aligned on the 11 landmarks seen, is within 0.35 m RMSE of the Vicon map;
- it is within 0.25 m RMSE of the GTSAM batch smoother's map (SE(2)-aligned: the two agree on the
  map's shape; their frames differ by the heading error accumulated before the first sighting).

The Vicon map is used with subjects 11 and 17 exchanged (``--swap-truth 11,17``): see
docs/results/real-data.md; without the exchange those two landmarks are about 6 m off in every
robot's smoothed map, while the other 13 agree to about 0.1 m.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from clients.importers import import_mrclam
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence
from reference.metrics import landmark_errors
from reference.smoother import smooth

MRCLAM1 = Path(os.environ.get("SOFASTSLAM_MRCLAM1", Path(__file__).resolve().parents[2] / "shared" / "datasets" / "utias_mrclam_dataset1"))

pytestmark = pytest.mark.skipif(
    not (MRCLAM1 / "Robot1_Odometry.dat").is_file(), reason=f"MRCLAM Dataset 1 not found at {MRCLAM1}"
)

VICON_BOUND_M = 0.35
SMOOTHER_BOUND_M = 0.25


@pytest.fixture(scope="module")
def first_minutes():
    r = import_mrclam(MRCLAM1, 1, duration_s=180.0, swap_truth=((11, 17),))
    return r.sequence


def test_sofastslam_map_within_bounds_of_vicon_and_smoother(first_minutes) -> None:
    seq = first_minutes
    assert seq.n_observations == 451 and np.unique(seq.obs_ids).size == 11  # 180 s from the delayed start (450 without the delay)
    est = make_estimator("sofastslam", FilterConfig.from_sequence(seq, particles=100), np.random.default_rng(0))
    run = run_sequence(est, seq)
    fin = run.final
    assert sorted(fin.landmark_ids.tolist()) == sorted(np.unique(seq.obs_ids).tolist())
    vicon = landmark_errors(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, seq.true_landmarks, align=True)
    assert vicon.ids.size == 11
    assert vicon.rmse < VICON_BOUND_M, f"map vs Vicon {vicon.rmse:.3f} m"

    sm = smooth(seq, huber_k=1.345, pose_cov_count=0)
    ref = landmark_errors(fin.landmark_ids, fin.landmarks, sm.landmark_ids, sm.landmarks, align=True)
    assert ref.ids.size == 11
    assert ref.rmse < SMOOTHER_BOUND_M, f"map vs GTSAM smoother {ref.rmse:.3f} m"
    sm_vicon = landmark_errors(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, seq.true_landmarks, align=True)
    assert sm_vicon.rmse < VICON_BOUND_M, f"smoother vs Vicon {sm_vicon.rmse:.3f} m"


def test_without_the_exchange_two_landmarks_are_metres_off(first_minutes) -> None:
    """The evidence for --swap-truth 11,17: with the files' mapping, the smoother misplaces exactly 11 and 17."""
    raw = import_mrclam(MRCLAM1, 1, duration_s=180.0).sequence
    sm = smooth(raw, huber_k=1.345, pose_cov_count=0)
    good = np.isin(sm.landmark_ids, [i for i in sm.landmark_ids if i not in (11, 17)])
    le = landmark_errors(sm.landmark_ids[good], sm.landmarks[good], raw.true_landmark_ids, raw.true_landmarks, align=True)
    assert le.rmse < VICON_BOUND_M
    both = landmark_errors(sm.landmark_ids, sm.landmarks, raw.true_landmark_ids, raw.true_landmarks, align=True)
    bad = both.errors[np.isin(both.ids, [11, 17])]
    assert bad.size == 2 and np.all(bad > 3.0)
