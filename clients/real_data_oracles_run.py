"""The causal heading bounds of MRCLAM Dataset 6 (:mod:`clients.real_data_oracles`) as a table, and filters against them.

``python -m clients.real_data_oracles_run --variant straight --filter-seeds 10 --try-seeds 10 --json
docs/results/real-data-oracles.json --page docs/results/real-data.md`` computes, per robot of Dataset 6
imported as the variant (:data:`clients.real_data_dataset6.VARIANTS`):

- every oracle of :func:`clients.real_data_oracles.oracle_bounds` (data only);
- with ``--filter-seeds N``: each of ``--estimators`` (M = 100) over seeds 0..N-1, no references, and each run's heading
  error against the epoch oracle (:func:`clients.real_data_oracles.filter_against_oracle`);
- with ``--try-seeds N``: the quick try of issue 13's target with each robot's own in-sample calibration and
  delay as its import (:func:`in_sample_import`; :func:`clients.real_data_sweep.sweep_robot`: the references on
  that import and the filter over N seeds, aligned errors, the target's verdict).

It prints the table and writes the JSON and the page's section between :data:`BEGIN` and :data:`END`
(after the Dataset 6 section; docs/real-data.md, "What any causal filter can reach"). ``--render JSON --page
PAGE`` rewrites the section from a saved JSON without computing anything.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence
from service.scoring import estimator_rng

from .importers import import_mrclam
from .importers.mrclam import DEFAULT_COMMAND_CALIBRATION, DEFAULT_COMMAND_DELAY_S
from .real_data_common import _environment, default_datasets
from .real_data_dataset6 import VARIANTS
from .real_data_oracles import filter_against_oracle, oracle_bounds
from .real_data_page6 import END as DATASET6_END
from .real_data_page6 import NAMES, TARGET_HEADING_RAD

__all__ = ["in_sample_import", "seed_row", "evaluate_oracles", "oracles_section", "write_section", "main", "BEGIN", "END"]

log = logging.getLogger(__name__)

BEGIN = "<!-- oracles:begin (written by python -m clients.real_data_oracles_run) -->"
END = "<!-- oracles:end -->"


def in_sample_import(base: dict[str, Any], fit: dict[str, Any]) -> dict[str, Any]:
    """``import_mrclam`` keyword arguments whose commands are ``base``'s followed by the in-sample ``fit``
    (:func:`clients.real_data_oracles.in_sample_calibration`, not split by turn): ``v'' = a a0 v``,
    ``omega'' = b (b0 omega + c0) + c``, delay ``d0 + d``."""
    a0, b0, c0 = base.get("command_calibration") or DEFAULT_COMMAND_CALIBRATION
    d0 = base.get("command_delay_s", DEFAULT_COMMAND_DELAY_S)
    a, b, c = fit["speed_scale"], fit["yaw_scale"], fit["yaw_bias_radps"]
    out = {k: v for k, v in base.items() if k not in ("command_calibration", "command_delay_s")}
    out["command_calibration"] = [round(a * a0, 5), round(b * b0, 5), round(b * c0 + c, 6)]
    out["command_delay_s"] = round(d0 + fit["extra_delay_s"], 3)
    return out


def seed_row(seed: int, d: dict[str, Any]) -> dict[str, Any]:
    """One run's row of the filter table from :func:`clients.real_data_oracles.filter_against_oracle`'s answer."""
    return {"seed": seed, **{k: d["filter"][k] for k in ("heading_rmse_rad", "heading_std_rad", "heading_aligned_rmse_rad",
                                                         "position_aligned_rmse_m")},
            **{k: v for k, v in d.items() if not isinstance(v, dict)}}


def _filter_runs(seq: Any, estimator: str, seeds: list[int], particles: int) -> dict[str, Any]:
    runs = []
    for s in seeds:
        est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=particles), estimator_rng(s))
        runs.append(seed_row(s, filter_against_oracle(seq, run_sequence(est, seq).mean_poses)))
    return {"particles": particles, "seeds": runs}


def evaluate_oracles(root: Path, robots: list[int], variant: str, filter_seeds: int = 0, try_seeds: int = 0,
                     particles: int = 100, estimators: tuple[str, ...] = ("sofastslam",)) -> dict[str, Any]:
    """Per robot: the oracles, and the optional filter runs and target try (module doc)."""
    if variant not in VARIANTS:
        raise ValueError(f"--variant: expected one of {sorted(VARIANTS)}, got {variant!r}")
    kwargs = VARIANTS[variant][1]
    out: dict[str, Any] = {"variant": variant, "import": kwargs, "particles": particles, "robots": {}}
    for robot in robots:
        t0 = time.perf_counter()
        seq = import_mrclam(root, robot, **kwargs).sequence
        rec: dict[str, Any] = {"oracles": oracle_bounds(seq)}
        if filter_seeds:
            rec["filters"] = {e: _filter_runs(seq, e, list(range(filter_seeds)), particles) for e in estimators}
        if try_seeds:
            from .real_data_sweep import sweep_robot  # the references: GTSAM, only for the try

            kw = in_sample_import(kwargs, rec["oracles"]["in_sample"]["fit"])
            rec["try_in_sample"] = {"import": kw, **sweep_robot(root, robot, kw, particles, list(range(try_seeds)))}
        rec["wall_time_s"] = time.perf_counter() - t0
        out["robots"][str(robot)] = rec
        log.info("oracles robot %d: %.1f s", robot, rec["wall_time_s"])
    return out


def _n(v: Any, fmt: str = "{:.3f}") -> str:
    return "–" if v is None else fmt.format(v)


def _mw(vals: list[float], fmt: str = "{:.3f}") -> str:
    return f"{fmt.format(float(np.median(vals)))} ({fmt.format(float(np.max(vals)))})" if vals else "–"


def oracles_section(res: dict[str, Any], command: str, env: dict[str, Any] | None = None) -> list[str]:
    """The page's lines, markers included."""
    L = [BEGIN, "### What any causal filter can reach: heading oracles (issue 13)", ""]
    a = L.append
    gen = f"Generated by `{command}`"
    if env:
        gen += (f" (commit `{env.get('commit')}`, {env.get('date_utc')}; 1-min load average "
                f"{env.get('load_average_1min_at_start')} at the start)")
    a(gen + f"; import '{res['variant']}' (`{res['import']}`). Heading RMSE after every control against Vicon "
      "(clients/real_data_oracles.py; docs/real-data.md, 'What any causal filter can reach'). Oracles, each reset to the "
      "Vicon pose at every detection and carried through the gaps by the commands: 'epoch' as imported; 'in-sample' "
      "with the constant speed scale, yaw-rate scale and bias and extra delay fitted on the robot's own Vicon to minimise "
      "this very error; 'best constant' the same with a yaw-rate scale per turn direction and a free constant heading "
      "offset (the error's standard deviation: what no rotation can remove); 'causal' with the yaw-rate scale and bias "
      "refitted at every detection on the Vicon before it (best window and prior kept). 'hindsight': the least heading "
      "RMSE of any track that follows the in-sample calibrated commands between detections, each stretch's offset chosen "
      "after the fact (a bound that is not causal). Each filter's heading error split as eps (its error at the last detection, carried on) + o (the epoch oracle's).")
    a("")
    a("| robot | epoch raw / std / aligned (position [m]) | in-sample (fit: a, b, c, delay) | best constant | causal "
      "(window, prior) | hindsight | largest stretches of the epoch oracle (start s, length s: share of squared error) |")
    a("|---|---|---|---|---|---|---|")
    for robot, rec in res["robots"].items():
        o = rec["oracles"]
        ep, ins, best, cau, hs = o["epoch"], o["in_sample"], o["in_sample_split"], o["causal"], o["segment_in_sample"]
        f = ins["fit"]
        gaps = "; ".join(f"{g['start_s']:.0f}, {g['length_s']:.0f}: {100 * g['share']:.0f} %" for g in ep["worst_gaps"][:2])
        a(f"| {robot} | {ep['heading_rmse_rad']:.3f} / {ep['heading_std_rad']:.3f} / {_n(ep['heading_aligned_rmse_rad'])} "
          f"({ep['position_rmse_m']:.3f}) | "
          f"{ins['heading_rmse_rad']:.3f} ({f['speed_scale']:.3f}, {f['yaw_scale']:.3f}, {f['yaw_bias_radps']:+.4f}, "
          f"{f['extra_delay_s']:+.2f} s) | {best['heading_std_rad']:.3f} | {cau['heading_rmse_rad']:.3f} "
          f"({_n(cau['window_s'], '{:g} s') if cau['window_s'] is not None else 'all'}, x{cau['prior_scale']:g}) | "
          f"{hs['heading_rmse_rad']:.3f} | {gaps} |")
    a("")
    frows = [(r, e, fr["seeds"], rec["oracles"]) for r, rec in res["robots"].items() for e, fr in (rec.get("filters") or {}).items()]
    if frows:
        a(f"The filters against the epoch oracle (M = {res['particles']}, {len(frows[0][2])} seeds, median (worst)): the "
          "standard deviation of the heading error (a lower bound on the aligned RMSE) and the aligned RMSE; "
          "var(eps) + 2 cov(eps, o), what the filter adds to the oracle's variance (negative: below it); 'needed': the "
          "value that would bring the standard deviation to the target, 0.1² - var(o); 'drift': the rms change of eps "
          "within a stretch (0: the heading moves by the commands between detections).")
        a("")
        a("| robot | estimator | heading std [rad] | aligned [rad] | var(eps) + 2 cov(eps, o) [rad²] | needed [rad²] | "
          "var(eps) [rad²] | drift [rad] |")
        a("|---|---|---|---|---|---|---|---|")
        for robot, est, runs, o in frows:
            a(f"| {robot} | {NAMES.get(est, est)} | {_mw([s['heading_std_rad'] for s in runs])} | "
              f"{_mw([s['heading_aligned_rmse_rad'] for s in runs])} | {_mw([s['bracket_rad2'] for s in runs], '{:+.4f}')} | "
              f"{TARGET_HEADING_RAD ** 2 - o['epoch']['heading_std_rad'] ** 2:+.4f} | "
              f"{_mw([s['eps_var_rad2'] for s in runs], '{:.4f}')} | {_mw([s['eps_gap_drift_rms_rad'] for s in runs], '{:.1e}')} |")
        a("")
    tries = [(r, rec["try_in_sample"]) for r, rec in res["robots"].items() if rec.get("try_in_sample")]
    if tries:
        a(f"Quick try: SOFastSLAM (M = {res['particles']}) with each robot's own in-sample calibration and delay as its "
          f"import (in sample by construction), {len(tries[0][1]['seeds'])} seeds, after the SE(2) alignment; the "
          "references rerun on the same import:")
        a("")
        a("| robot | import (command_calibration; delay) | smoother position / heading | position median (worst) | "
          "x smoother | heading median (worst) | target |")
        a("|---|---|---|---|---|---|---|")
        for robot, t in tries:
            kw = t["import"]
            a(f"| {robot} | {kw['command_calibration']}; {kw['command_delay_s']} s | {t['smoother']['position_m']:.3f} / "
              f"{t['smoother']['heading_rad']:.3f} | {t['position_median_m']:.3f} ({t['position_worst_m']:.3f}) | "
              f"{t['position_worst_ratio']:.3f}x | {t['heading_median_rad']:.3f} ({t['heading_worst_rad']:.3f}) | "
              f"{'met' if t['met'] else 'missed'} |")
        a("")
    reach = [r for r, rec in res["robots"].items() if rec["oracles"]["in_sample_split"]["heading_std_rad"] < TARGET_HEADING_RAD]
    a(f"Robots whose best constant oracle is below {TARGET_HEADING_RAD:g} rad: {', '.join(reach) or 'none'}.")
    a("")
    L.append(END)
    return L


def write_section(page: Path, lines: list[str]) -> None:
    """In place of the marked section, else right after the Dataset 6 section, else at the end."""
    block = "\n".join(lines)
    text = page.read_text() if page.is_file() else "# Real data\n"
    if BEGIN in text and END in text:
        i, j = text.index(BEGIN), text.index(END) + len(END)
        text = text[:i] + block + text[j:]
    elif DATASET6_END in text:
        j = text.index(DATASET6_END) + len(DATASET6_END)
        text = text[:j] + "\n\n" + block + text[j:]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    page.write_text(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.real_data_oracles_run", description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="straight", help=f"import variant, one of {sorted(VARIANTS)} (default straight)")
    p.add_argument("--robots", default="1,2,3,4,5")
    p.add_argument("--filter-seeds", type=int, default=0, help="filter seeds against the oracle (default 0: none)")
    p.add_argument("--estimators", default="sofastslam", help="filters run with --filter-seeds (default sofastslam)")
    p.add_argument("--try-seeds", type=int, default=0, help="seeds of the in-sample calibration try (default 0: none)")
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--datasets", default=None, help="folder holding utias_mrclam_dataset6/ (default ../shared/datasets)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--page", default=None, help="write the table into this page (docs/results/real-data.md)")
    p.add_argument("--render", default=None, metavar="JSON",
                   help="compute nothing: write the section of a saved --json into --page (its own command and date kept)")
    a = p.parse_args(argv)
    if a.render:
        saved = json.loads(Path(a.render).read_text())
        lines = oracles_section(saved, saved["command"], saved.get("environment"))
        print("\n".join(lines[2:-1]))
        if a.page:
            write_section(Path(a.page), lines)
        return 0
    if a.filter_seeds < 0 or a.try_seeds < 0 or a.particles < 1:
        raise ValueError("--filter-seeds and --try-seeds: expected integers >= 0; --particles >= 1")
    root = (Path(a.datasets) if a.datasets else default_datasets()) / "utias_mrclam_dataset6"
    env = _environment()
    t0 = time.perf_counter()
    res = evaluate_oracles(root, [int(r) for r in a.robots.split(",")], a.variant, a.filter_seeds, a.try_seeds, a.particles,
                           tuple(e.strip() for e in a.estimators.split(",") if e.strip()))
    res["environment"], res["wall_time_s"] = env, time.perf_counter() - t0
    command = "python -m clients.real_data_oracles_run " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    res["command"] = command
    lines = oracles_section(res, command, env)
    print("\n".join(lines[2:-1]))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, sort_keys=True, allow_nan=False) + "\n")
    if a.page:
        write_section(Path(a.page), lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
