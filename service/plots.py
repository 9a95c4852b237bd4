"""PNG plots of a score: trajectories with the maps and 2-sigma ellipses, and errors over time.

Uses matplotlib's object API with the Agg canvas (no global backend, no display needed).
The score's types come from ``service/score_types.py``, which ``service/scoring.py`` also
imports: the two modules do not import each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from numpy.typing import NDArray

from reference import metrics as M

from .score_types import ScoreRun, truth_at

__all__ = ["write_plots", "ellipse_params"]


def ellipse_params(cov: NDArray[np.float64], nsigma: float = 2.0) -> tuple[float, float, float]:
    """Width, height (full axes, metres) and angle (degrees) of the ``nsigma`` ellipse of a 2x2 covariance."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.maximum(vals, 0.0)
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
    return 2 * nsigma * float(np.sqrt(vals[1])), 2 * nsigma * float(np.sqrt(vals[0])), angle


def _ellipses(ax, xy: NDArray[np.float64], covs: NDArray[np.float64], color: str) -> None:
    for m, c in zip(xy, covs):
        if np.all(np.isfinite(c)):
            w, h, a = ellipse_params(c)
            ax.add_patch(Ellipse(tuple(m), w, h, angle=a, fill=False, edgecolor=color, linewidth=0.8))


def write_plots(sr: ScoreRun, out_dir: str | Path, title: str = "") -> list[Path]:
    """Write ``trajectories.png`` and ``errors.png`` into ``out_dir`` (created); return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seq, run, sm, ca = sr.seq, sr.run, sr.smoother, sr.causal
    written: list[Path] = []

    fig = Figure(figsize=(9, 8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if seq.truth_poses is not None:
        ax.plot(seq.truth_poses[:, 0], seq.truth_poses[:, 1], color="k", lw=1.0, label="truth")
    ax.plot(sm.dead_reckoning[:, 0], sm.dead_reckoning[:, 1], color="0.6", lw=0.8, ls=":", label="dead reckoning")
    ax.plot(run.mean_poses[:, 0], run.mean_poses[:, 1], color="tab:red", lw=1.0, label="filter (weighted mean)")
    ax.plot(sm.poses[:, 0], sm.poses[:, 1], color="tab:blue", lw=1.0, label="GTSAM smoother")
    ax.plot(ca.poses[:, 0], ca.poses[:, 1], color="tab:green", lw=0.8, ls="--", label="iSAM2 (causal)")
    if seq.true_landmarks is not None:
        ax.plot(seq.true_landmarks[:, 0], seq.true_landmarks[:, 1], "k*", ms=7, label="true landmarks")
    fin = run.final
    ax.plot(fin.landmarks[:, 0], fin.landmarks[:, 1], "+", color="tab:red", label="filter map (best particle)")
    _ellipses(ax, fin.landmarks, fin.landmark_covs, "tab:red")
    ax.plot(sm.landmarks[:, 0], sm.landmarks[:, 1], "x", color="tab:blue", label="smoother map")
    _ellipses(ax, sm.landmarks, sm.landmark_covs, "tab:blue")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"trajectories and maps, 2-sigma ellipses  {title}".strip())
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)  # beside the map, never on it
    ax.grid(True, lw=0.3)
    p = out / "trajectories.png"
    fig.savefig(p, dpi=120, bbox_inches="tight")
    written.append(p)

    if seq.truth_poses is not None and seq.truth_stamps_ns is not None:
        t0 = seq.start_stamp_ns
        ts = (seq.control_stamps_ns - t0) * 1e-9
        truth = truth_at(seq, seq.control_stamps_ns)
        kf_truth = truth_at(seq, ca.keyframe_stamps_ns)
        fig = Figure(figsize=(10, 6))
        FigureCanvasAgg(fig)
        ax1 = fig.add_subplot(2, 1, 1)
        ax1.plot(ts, M.position_errors(sm.dead_reckoning[1:], truth), color="0.6", lw=0.8, label="dead reckoning")
        ax1.plot(ts, M.position_errors(run.mean_poses, truth), color="tab:red", lw=0.8, label="filter")
        kts = (ca.keyframe_stamps_ns - t0) * 1e-9
        ax1.plot(kts, M.position_errors(ca.poses, kf_truth), color="tab:green", lw=0.8, label="iSAM2 (causal)")
        ax1.plot(ts, M.position_errors(sm.control_poses[1:], truth), color="tab:blue", lw=0.8, label="smoother")
        ax1.set_ylabel("position error [m]")
        ax1.set_title(f"errors against the truth  {title}".strip())
        ax1.legend(loc="upper left", fontsize=8)
        ax1.grid(True, lw=0.3)
        ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
        ax2.plot(ts, np.degrees(np.abs(M.heading_errors(run.mean_poses, truth))), color="tab:red", lw=0.8, label="filter")
        ax2.plot(
            ts, np.degrees(np.abs(M.heading_errors(sm.control_poses[1:], truth))), color="tab:blue", lw=0.8, label="smoother"
        )
        ax2.plot(kts, np.degrees(np.abs(M.heading_errors(ca.poses, kf_truth))), color="tab:green", lw=0.8,
                 label="iSAM2 (causal)")
        ax2.set_ylabel("|heading error| [deg]")
        ax2.legend(loc="upper left", fontsize=8)
        ax2.set_xlabel("time [s]")
        ax2.grid(True, lw=0.3)
        p = out / "errors.png"
        fig.savefig(p, dpi=120)
        written.append(p)
    return written
