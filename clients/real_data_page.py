"""``docs/results/real-data.md`` and its plots from the numbers of :func:`clients.real_data.evaluate`.

Every number on the page comes from the result dict; the prose around them only states what was
measured and how. Plots use matplotlib's object API with the Agg canvas.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from reference import metrics as M

from .importers import mrclam
from .real_data_page6 import dataset6_section

__all__ = ["write_page", "write_plots", "TARGETS_S"]

#: Wall-time targets of issue 7 (whole run, M = 100).
TARGETS_S = {"mrclam": 15.0, "victoria": 60.0}

NAMES = {"sofastslam": "SOFastSLAM", "fastslam2": "FastSLAM 2.0", "fastslam1": "FastSLAM 1.0", "ufastslam": "UFastSLAM"}
COLORS = {"sofastslam": "tab:red", "fastslam2": "tab:orange", "fastslam1": "tab:purple", "ufastslam": "tab:green"}


def _n(v: Any, fmt: str = "{:.3f}", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v) + unit


def _new_fig(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def write_plots(res: dict[str, Any], out: Path) -> list[Path]:
    written: list[Path] = []
    if "mrclam" in res:
        p = res["mrclam"]["_plots"]
        robots = sorted(p)
        fig = _new_fig(4.2 * len(robots), 5.2)
        for k, robot in enumerate(robots):
            d = p[robot]
            seq, sm = d["seq"], d["smoother"]
            ax = fig.add_subplot(1, len(robots), k + 1)
            ax.plot(seq.true_landmarks[:, 0], seq.true_landmarks[:, 1], "k*", ms=8, label="Vicon landmarks")
            le = M.landmark_errors(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, seq.true_landmarks, align=True)
            tf = M.align_se2(sm.landmarks[le.est_index], seq.true_landmarks[le.ref_index])
            sp = tf.apply_points(sm.control_poses[:, :2])
            ax.plot(sp[:, 0], sp[:, 1], color="tab:blue", lw=0.5, alpha=0.7, label="GTSAM smoother path")
            for est, run in d["runs"].items():
                fin = run.final
                lf = M.landmark_errors(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, seq.true_landmarks, align=True)
                tff = M.align_se2(fin.landmarks[lf.est_index], seq.true_landmarks[lf.ref_index])
                lm = tff.apply_points(fin.landmarks)
                ax.plot(lm[:, 0], lm[:, 1], "+", color=COLORS.get(est, "tab:gray"), ms=10, mew=1.5, label=f"{NAMES.get(est, est)} map")
            ax.set_title(f"robot {robot}")
            ax.set_aspect("equal")
            ax.grid(True, lw=0.3)
            if k == 0:
                ax.legend(fontsize=7, loc="lower left")
        fig.suptitle("MRCLAM Dataset 1: maps SE(2)-aligned to the Vicon landmarks (11/17 exchanged)", fontsize=10)
        path = out / "real-data-mrclam.png"
        fig.savefig(path, dpi=90)
        written.append(path)
    if "victoria" in res:
        d = res["victoria"]["_plots"]
        seq = d["seq"]
        ests = list(d["runs"])
        fig = _new_fig(7.5 * len(ests), 7.5)
        for k, est in enumerate(ests):
            run, sm = d["runs"][est]
            ax = fig.add_subplot(1, len(ests), k + 1)
            ax.plot(d["dr"][:, 0], d["dr"][:, 1], color="0.6", lw=0.6, ls=":", label="dead reckoning")
            ax.plot(seq.truth_poses[:, 0], seq.truth_poses[:, 1], ".", color="k", ms=2, label="GPS (valid fixes)")
            if sm is not None:
                ax.plot(sm.control_poses[:, 0], sm.control_poses[:, 1], color="tab:blue", lw=0.7, label="GTSAM smoother (filter's association)")
            ax.plot(run.mean_poses[:, 0], run.mean_poses[:, 1], color=COLORS.get(est, "tab:gray"), lw=0.8, label=f"{NAMES.get(est, est)} (weighted mean)")
            lm = run.final.landmarks
            ax.plot(lm[:, 0], lm[:, 1], "+", color=COLORS.get(est, "tab:gray"), ms=3, lw=0.5, label=f"map ({lm.shape[0]} landmarks)")
            ax.set_aspect("equal")
            ax.grid(True, lw=0.3)
            ax.set_title(f"Victoria Park, {NAMES.get(est, est)}, unknown association")
            ax.legend(fontsize=7, loc="lower left")
        path = out / "real-data-victoria.png"
        fig.savefig(path, dpi=90)
        written.append(path)
    if "gtsam_graph" in res:
        d = res["gtsam_graph"]["_plots"]
        sm = d["smoother"]
        fig = _new_fig(8, 7.5)
        ax = fig.add_subplot(1, 1, 1)
        ax.plot(sm.control_poses[:, 0], sm.control_poses[:, 1], color="tab:blue", lw=0.8, label="GTSAM smoother")
        ax.plot(sm.landmarks[:, 0], sm.landmarks[:, 1], "o", mfc="none", color="tab:blue", ms=5, label="smoother landmarks")
        for label, run in d["runs"].items():
            est, _, variant = label.partition(" (")
            if not variant.startswith("odometry"):
                continue  # the file's own noise diverges; plot the inflated runs
            c = COLORS.get(est, "tab:gray")
            name = f"{NAMES.get(est, est)} ({variant}"
            ax.plot(run.final.path[:, 0], run.final.path[:, 1], color=c, lw=0.6, label=f"{name} best-particle path")
            ax.plot(run.final.landmarks[:, 0], run.final.landmarks[:, 1], "+", color=c, ms=6, label=f"{name} map")
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7)
        ax.set_title("GTSAM victoria_park.txt (known ids): smoother vs filters")
        path = out / "real-data-gtsam-graph.png"
        fig.savefig(path, dpi=90)
        written.append(path)
    return written


def _starts(sm: dict[str, Any]) -> str:
    """'dead reckoning: error E, ...' for the smoother starts tried."""
    parts = []
    for name, r in sm.get("starts", {}).items():
        parts.append(f"{name}: " + (f"error {r['final_error']:.6g}" if "final_error" in r else f"failed ({r.get('error', '')[:60]})"))
    return "; ".join(parts)


def _target(wall: float | None, target: float) -> str:
    if wall is None:
        return "–"
    return f"{'met' if wall < target else '**missed**'} (< {target:g} s)"


def write_page(res: dict[str, Any], out: Path, command: str) -> Path:
    """Write ``real-data.md`` (and the plots) into ``out``; return the page's path."""
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(res, out)
    env = res["environment"]
    ests = res["estimators"]
    L: list[str] = []
    a = L.append
    a("# Real data: MRCLAM Datasets 1 and 6, Victoria Park, GTSAM's Victoria Park graph")
    a("")
    a(f"Generated by `{command}` (commit `{env['commit']}`, {env['date_utc']}), {', '.join(NAMES.get(e, e) for e in ests)} "
      f"with M = {res['particles']} particles, seed {res['seed']}, GTSAM batch smoother with Huber k = {res['huber_k']} on the "
      f"bearing-range factors. Machine: {env['cpu']}, {env['cpus']} CPUs shared with other jobs (1-min load average "
      f"{env['load_average_1min_at_start']} at the start), so wall times are upper bounds. Total {res['total_wall_time_s']} s.")
    a("Wall times exclude the one-time numba compilation (`run_sequence`'s warm-up); real-time factor = log duration / wall time.")
    a("")
    a("## Commands")
    a("")
    a("```sh")
    a(command + "   # regenerates this page, real-data.json and the PNGs")
    a("# the same data through the ordinary commands:")
    a("sofastslam import mrclam ../shared/datasets/utias_mrclam_dataset1 --robot 1 --swap-truth 11,17 -o mrclam1-r1.mcap   # robots 1-5")
    a("sofastslam import victoria ../shared/datasets/victoria_park -o victoria.mcap")
    a("sofastslam import gtsam-graph ../shared/datasets/victoria_park/gtsam_isam_graph/victoria_park.txt -o victoria-graph.mcap")
    for e in ests:
        a(f"sofastslam score mrclam1-r1.mcap --estimator {e} --particles {res['particles']} --seed {res['seed']} --huber {res['huber_k']}")
    a("```")
    a("")
    a("## Targets")
    a("")
    a("| run | estimator | wall time | real-time factor | target |")
    a("|---|---|---|---|---|")
    if "mrclam" in res:
        for robot, rec in res["mrclam"]["robots"].items():
            for e, fr in rec["filters"].items():
                t = fr["timing"]
                a(f"| MRCLAM robot {robot} ({t['log_duration_s']} s) | {NAMES.get(e, e)} | {_n(t['wall_time_s'], '{:.2f}', ' s')} | "
                  f"{_n(t['real_time_factor'], '{:.0f}')} | {_target(t['wall_time_s'], TARGETS_S['mrclam'])} |")
    if "victoria" in res:
        v = res["victoria"]
        for e, fr in v["filters"].items():
            t = fr["timing"]
            a(f"| Victoria Park ({t['log_duration_s']} s, {v['observations']} detections) | {NAMES.get(e, e)} | "
              f"{_n(t['wall_time_s'], '{:.1f}', ' s')} | {_n(t['real_time_factor'], '{:.1f}')} | {_target(t['wall_time_s'], TARGETS_S['victoria'])} |")
    a("")
    if "mrclam" in res:
        _mrclam_section(res["mrclam"], a)
    if "mrclam6" in res:
        L.extend(dataset6_section(res["mrclam6"], command, res["mrclam6"].get("environment")))
        a("")
    if "victoria" in res:
        _victoria_section(res["victoria"], a)
    if "gtsam_graph" in res:
        _graph_section(res["gtsam_graph"], a)
    a("## Noise settings")
    a("")
    a(f"- MRCLAM: the importer's defaults (`clients/importers/mrclam.py`): sigma_range {mrclam.DEFAULT_SIGMA_RANGE_M:g} m, "
      f"sigma_bearing {mrclam.DEFAULT_SIGMA_BEARING_RAD:g} rad, control noise ({mrclam.DEFAULT_CONTROL_NOISE[0]:g} m/s, "
      f"{mrclam.DEFAULT_CONTROL_NOISE[1]:g} rad/s) per command (~67 Hz), commands delayed by "
      f"{mrclam.DEFAULT_COMMAND_DELAY_S:g} s. The sensor sigmas are about 1.5-2x the spread of the GTSAM smoother's "
      "residuals over the first 400 s of Dataset 1's robots 1-3 (robust std of range 0.08-0.11 m, bearing 0.010-0.012 rad); "
      "the control noise and the delay were measured against Dataset 6's Vicon truth (docs/real-data.md, 'Noise'). "
      "Dataset 1 has no robot ground truth here, so `--estimate-noise` (which needs it) was not used on it.")
    a("- Victoria Park: the importer's defaults (`clients/importers/victoria.py`): sigma_range 1.0 m, sigma_bearing 0.03 rad, "
      "speed 0.447 m/s and steer 0.158 rad per 25 ms input (RFS-SLAM's `varuv` 0.2 and `varur` 0.025; RFS-SLAM's "
      "measurement variances, 0.025 m² and 2.5e-5 rad², are used there with a 75x inflation, i.e. 1.37 m and 0.043 rad). "
      "On the first 600 s, 1.0 m / 0.03 rad mapped 272 landmarks at 1.33 m GPS RMSE, 0.5 m / 0.02 rad 358 at 1.49 m.")
    a("- GTSAM graph: the file's own sigmas (odometry 0.01 m, 0.002 m, 0.002 rad; LANDMARK v1 = 0.4 read as GTSAM does, "
      "sigma_range 0.632 m, sigma_bearing 0.2 rad).")
    a("")
    if plots:
        a("## Plots")
        a("")
        for p in plots:
            a(f"![{p.stem}]({p.name})")
            a("")
    page = out / "real-data.md"
    old = page.read_text() if page.is_file() else ""
    page.write_text("\n".join(L) + "\n")
    _keep_oracles_section(page, old)
    return page


def _keep_oracles_section(page: Path, old: str) -> None:
    """Put back the heading oracles' section (``python -m clients.real_data_oracles_run`` writes it between its
    markers; a full ``real-data`` run does not compute it) where it belongs in the rewritten page."""
    from .real_data_oracles_run import BEGIN, END, write_section  # imported here: the oracles import the filters

    if BEGIN in old and END in old:
        i, j = old.index(BEGIN), old.index(END) + len(END)
        write_section(page, old[i:j].split("\n"))


def _mrclam_section(m: dict[str, Any], a) -> None:  # noqa: ANN001
    a("## UTIAS MRCLAM Dataset 1, robots 1-5 (known association)")
    a("")
    a("Unicycle commands (~98k per robot, zero-order hold), barcoded landmark detections with ids; robot-to-robot sightings "
      "and the spurious barcode 43 dropped. No robot ground truth is in this copy of Dataset 1, so the trajectory cannot be "
      "scored against Vicon; each run starts at (0, 0, 0) and maps are compared with the Vicon landmarks after an SE(2) "
      "alignment on the matched landmarks. Filter vs GTSAM: the same log through the batch smoother; path = RMSE of the "
      "filter's best-particle path against the smoother's keyframe poses (as `sofastslam score` reports "
      "`filter_vs_reference.path_rmse_m`), as is and SE(2)-aligned; map = RMSE by id, as is and SE(2)-aligned. Both "
      "estimates start at the same pose, but the heading drift before the first landmark sighting (about 3 s) leaves "
      "their frames rotated against each other within its uncertainty, which the aligned columns remove.")
    a("")
    a("| robot | estimator | map vs Vicon, aligned RMSE (max) | same, files' 11/17 | vs GTSAM: path RMSE | path aligned | map RMSE | map aligned | final position diff | wall | RTF |")
    a("|---|---|---|---|---|---|---|---|---|---|---|")
    for robot, rec in m["robots"].items():
        for e, fr in rec["filters"].items():
            v, vf, s, t = fr["vs_vicon"], fr["vs_vicon_files_mapping"], fr["vs_smoother"], fr["timing"]
            a(f"| {robot} | {NAMES.get(e, e)} | {_n(v.get('aligned_rmse_m'))} m ({_n(v.get('aligned_max_m'))}) | "
              f"{_n(vf.get('aligned_rmse_m'))} m | {_n(s['path_rmse_m'])} m | {_n(s['path_aligned_rmse_m'])} m | {_n(s['map']['rmse_m'])} m | "
              f"{_n(s['map'].get('aligned_rmse_m'))} m | {_n(s['final_position_difference_m'])} m | "
              f"{_n(t['wall_time_s'], '{:.2f}')} s | {_n(t['real_time_factor'], '{:.0f}')} |")
    a("")
    a("The GTSAM smoother itself (Huber), same alignment. It is run by Levenberg-Marquardt from three kinds of start "
      "(dead reckoning; the causal iSAM2 pass; each filter's path and map; `sofastslam score` does the same) and the lowest "
      "final error is kept: from dead reckoning alone LM can stop in a local minimum on these 25-minute runs.")
    a("")
    a("| robot | controls | epochs | detections | landmarks | smoother map vs Vicon (aligned RMSE, max) | with the files' 11/17 | errors of 11 and 17 with the files' mapping | kept start (final errors of the starts) | smoother wall |")
    a("|---|---|---|---|---|---|---|---|---|---|")
    for robot, rec in m["robots"].items():
        sv, svf = rec["smoother"]["vs_vicon"], rec["smoother"]["vs_vicon_files_mapping"]
        bad = ", ".join(f"{k}: {_n(v, '{:.2f}')} m" for k, v in rec["smoother"]["files_mapping_errors_m"].items())
        a(f"| {robot} | {rec['controls']} | {rec['epochs']} | {rec['observations']} | {rec['landmarks_seen']} | "
          f"{_n(sv.get('aligned_rmse_m'))} m ({_n(sv.get('aligned_max_m'))}) | {_n(svf.get('aligned_rmse_m'))} m | {bad} | "
          f"{rec['smoother']['start']} ({_starts(rec['smoother'])}) | {_n(rec['smoother']['wall_time_s'], '{:.1f}')} s |")
    a("")
    a("**Landmarks 11 and 17.** With the files' barcode mapping (Barcodes.dat: subject 11 = barcode 18, 17 = barcode 61) the "
      "maps place landmark 11 where Landmark_Groundtruth.dat has 17 and vice versa, for every robot, while the other 13 "
      "landmarks agree with Vicon to about a decimetre (table above and `tests/test_real_data.py`). The evaluation therefore "
      "imports with `--swap-truth 11,17` (the true map's two positions exchanged; observations untouched). The importer's "
      "default keeps the files as they are.")
    a("")


def _victoria_section(v: dict[str, Any], a) -> None:  # noqa: ANN001
    a("## Victoria Park (unknown association)")
    a("")
    a(f"ACFR vehicle model (the pose is the laser's), {v['controls']} inputs at 40 Hz, {v['observations']} tree detections in "
      f"{v['epochs']} scans without ids, {v['gps_fixes']} valid GPS fixes as position-only truth. "
      + " ".join(n for n in v["notes"] if n.startswith("frame")) + ".")
    dr = v["dead_reckoning_vs_gps"]
    a(f"Dead reckoning against GPS: RMSE {_n(dr['rmse_m'], '{:.1f}')} m, max {_n(dr['max_m'], '{:.1f}')} m.")
    a("")
    a("| estimator | landmarks mapped | vs GPS: RMSE (median, max) | aligned RMSE | smoother vs GPS | filter vs GTSAM: path RMSE | path aligned | map RMSE (by id) | final position diff | wall | RTF |")
    a("|---|---|---|---|---|---|---|---|---|---|---|")
    for e, fr in v["filters"].items():
        g, t = fr["vs_gps"], fr["timing"]
        sm = fr.get("smoother", {})
        smg = sm.get("vs_gps", {})
        vs = fr.get("vs_smoother", {"path_rmse_m": None, "map": {}, "final_position_difference_m": None})
        a(f"| {NAMES.get(e, e)} | {fr['landmarks_mapped']} | {_n(g['rmse_m'], '{:.2f}')} m ({_n(g['median_m'], '{:.2f}')}, "
          f"{_n(g['max_m'], '{:.1f}')}) | {_n(g['aligned_rmse_m'], '{:.2f}')} m | {_n(smg.get('rmse_m'), '{:.2f}')} m | "
          f"{_n(vs['path_rmse_m'], '{:.2f}')} m | {_n(vs.get('path_aligned_rmse_m'), '{:.2f}')} m | {_n(vs['map'].get('rmse_m'), '{:.2f}')} m | "
          f"{_n(vs['final_position_difference_m'], '{:.2f}')} m | {_n(t['wall_time_s'], '{:.1f}')} s | {_n(t['real_time_factor'], '{:.1f}')} |")
    a("")
    for e, fr in v["filters"].items():
        if "start" in fr.get("smoother", {}):
            a(f"- smoother over {NAMES.get(e, e)}'s association: kept the {fr['smoother']['start']} start ({_starts(fr['smoother'])}).")
    a("")
    a("The smoother runs over each filter's own association (rebuilt from its best particle, as `sofastslam score` does for "
      "logs without ids), so 'filter vs GTSAM' measures how far the filter is from the optimum of its own data association; "
      "the GPS columns measure both against the (poor) GPS.")
    a("")


def _graph_section(g: dict[str, Any], a) -> None:  # noqa: ANN001
    a("## GTSAM's Victoria Park graph (`victoria_park.txt`, known ids)")
    a("")
    sm = g["smoother"]
    x = sm.get("vs_gtsam_load2d", {})
    a(f"{g['controls']} odometry controls, {g['observations']} landmark observations of {g['landmarks']} landmarks "
      f"(the file has no time: one pose per second). Smoother: {sm['keyframes']} keyframes, {sm['iterations']} LM iterations "
      f"from the {sm['start']} start, {_n(sm['wall_time_s'], '{:.1f}')} s for all starts ({_starts(sm)}). "
      f"Cross-check: GTSAM's own `load2D` graph of the file (every pose, the file's factors) optimised by LM from our "
      f"solution ends {_n(x.get('keyframe_position_rmse_m'), '{:.2f}')} m (keyframe position RMSE) and "
      f"{_n(x.get('landmark_rmse_m'), '{:.2f}')} m (landmarks) from it; the difference is our pre-integration (poses without "
      f"observations merged into keyframes, 1 mm / 1 mrad covariance floor).")
    a("")
    a("| odometry noise | estimator | path RMSE vs smoother | map RMSE vs smoother (by id) | map aligned | final position diff | wall | RTF |")
    a("|---|---|---|---|---|---|---|---|")
    for variant, by_est in g["filters"].items():
        for e, fr in by_est.items():
            s, t = fr["vs_smoother"], fr["timing"]
            noise = ", ".join(f"{v:.3g}" for v in fr["control_noise"])
            a(f"| {variant} ({noise}) | {NAMES.get(e, e)} | {_n(s['path_rmse_m'], '{:.2f}')} m | {_n(s['map']['rmse_m'], '{:.2f}')} m | "
              f"{_n(s['map'].get('aligned_rmse_m'), '{:.2f}')} m | {_n(s['final_position_difference_m'], '{:.2f}')} m | "
              f"{_n(t['wall_time_s'], '{:.2f}')} s | {_n(t['real_time_factor'], '{:.0f}')} |")
    a("")
