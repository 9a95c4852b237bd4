"""``run``/``score --option KEY=VALUE``: the estimator's options from the command line (docs/cli.md, "Estimator options").

One island is plain SOFastSLAM exactly (tests/test_islands.py), so ``run --estimator sofastslam-islands
--option islands=1`` prints the numbers of ``run --estimator sofastslam`` bit for bit, with and without
``--time-update per-particle``. A bad key, a bad value or a malformed flag is one line on stderr naming the
option and what was expected, exit status 2. The keys :mod:`clients.estimator_options` lists are those the
estimators' sources read.
"""

from __future__ import annotations

import inspect
import json
import re
import sys
from pathlib import Path
from typing import Any

import pytest

from clients.cli import main
from clients.estimator_options import ESTIMATOR_OPTIONS, options_from_args, parse_variant
from clients.simulator import SimConfig, simulate
from estimators.base import estimator_class, estimator_names
from service.mcaplog import write_sequence

#: run --json fields that are functions of the estimates alone (the wall time is not)
EXACT = ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean", "n_controls", "n_epochs")


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg, seq = simulate(SimConfig(loops=1, seed=5))
    path = tmp_path_factory.mktemp("options") / "run.mcap"
    write_sequence(path, cfg, seq)
    return path


def _run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main(list(argv) + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """The one stderr line of a refused command line (exit status 2), nothing on stdout."""
    assert main(argv) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and not cap.out, cap.err
    return lines[0]


@pytest.mark.parametrize("time_update", [None, "per-particle"])
def test_one_island_option_equals_plain_sofastslam(log: Path, capsys, time_update: str | None) -> None:
    tu = ["--time-update", time_update] if time_update else []
    common = [str(log), "--particles", "12", "--seed", "9", *tu]
    plain = _run_json(capsys, "run", *common, "--estimator", "sofastslam")
    one = _run_json(capsys, "run", *common, "--estimator", "sofastslam-islands", "--option", "islands=1")
    assert {k: one[k] for k in EXACT} == {k: plain[k] for k in EXACT}
    assert one["options"] == {"islands": 1} and "options" not in plain
    assert one["time_update"] == plain["time_update"] == (time_update or "equivariant")
    # the option reaches the estimator: four islands of three particles are another filter
    four = _run_json(capsys, "run", *common, "--estimator", "sofastslam-islands", "--option", "islands=4")
    assert four["position_rmse_m"] != one["position_rmse_m"]


def test_repeated_options_reach_resample_move(log: Path, capsys) -> None:
    common = [str(log), "--particles", "8", "--seed", "2", "--estimator", "sofastslam-rm"]
    a = _run_json(capsys, "run", *common, "--option", "lag=2", "--option", "mode=block")
    assert a["options"] == {"lag": 2, "mode": "block"}
    b = _run_json(capsys, "run", *common, "--option", "lag=2")
    assert a["position_rmse_m"] != b["position_rmse_m"]  # block sampling replays every epoch: another run
    assert main(["run", *common, "--option", "lag=2", "--option", "mode=block"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^estimator\s+sofastslam-rm \(M = 8 particles, seed 2, equivariant time update, lag=2, mode=block\)$",
                     text, re.M), text  # fmt: skip


@pytest.mark.parametrize("command", ["run", "score"])
@pytest.mark.parametrize(
    ("estimator", "option", "expected"),
    [
        ("sofastslam-islands", "isles=2", r"--option isles=2: unknown option of sofastslam-islands; expected one of \["),
        ("sofastslam", "lag=3", r"--option lag=3: unknown option of sofastslam; expected one of \["),
        ("sofastslam-islands", "islands=0", r"--option islands=0: option 'islands': expected an integer in \[1, "),
        ("sofastslam-islands", "islands=many", r"--option islands=many: option 'islands': expected an integer"),
        ("sofastslam-rm", "lag=0", r"--option lag=0: option 'lag': expected an integer number of epochs >= 1"),
        ("sofastslam-rm", "mode=both", r"--option mode=both: option 'mode': expected one of \['move', 'block'\]"),
        ("sofastslam", "h=abc", r"--option h=abc: could not convert string to float"),
        ("sofastslam", "islands", r"--option islands: expected KEY=VALUE, got 'islands'$"),
        ("sofastslam", "=3", r"--option =3: expected KEY=VALUE"),
    ],
)
def test_bad_option_is_one_line_and_exit_2(log: Path, capsys, command: str, estimator: str, option: str,
                                            expected: str) -> None:  # fmt: skip
    line = _error_line(capsys, [command, str(log), "--estimator", estimator, "--particles", "10", "--option", option])
    assert re.match(rf"sofastslam {command}: error: {expected}", line), line


def test_time_update_given_twice_and_option_twice(log: Path, capsys) -> None:
    line = _error_line(capsys, ["run", str(log), "--time-update", "per-particle", "--option", "time_update=per-particle"])
    assert "--time-update per-particle and --option time_update=per-particle: expected the time update given once" in line
    line = _error_line(capsys, ["run", str(log), "--estimator", "sofastslam-rm", "--option", "lag=2", "--option", "lag=3"])
    assert line.endswith("--option lag=3: 'lag' given twice; expected each option once")
    # the time update as an option is the same run as the flag
    common = [str(log), "--particles", "6", "--seed", "1"]
    flag = _run_json(capsys, "run", *common, "--time-update", "per-particle")
    opt = _run_json(capsys, "run", *common, "--option", "time_update=per-particle")
    assert {k: opt[k] for k in EXACT} == {k: flag[k] for k in EXACT} and opt["time_update"] == "per-particle"


def test_score_option(log: Path, capsys) -> None:
    """``score --option``: the filter section equals that of the plain estimator (islands=1), and the report
    names the options."""
    argv = ["score", str(log), "--particles", "6", "--seed", "4", "--quiet", "--single-start"]
    with_option = argv + ["--estimator", "sofastslam-islands", "--option", "islands=1"]
    one = _run_json(capsys, *with_option)
    plain = _run_json(capsys, *argv, "--estimator", "sofastslam")
    assert one["filter_vs_truth"] == plain["filter_vs_truth"]
    assert one["estimator_options"] == {"islands": 1} and "estimator_options" not in plain


def test_parser_is_shared_with_pareto_variants() -> None:
    from clients.experiments import pareto

    assert pareto.parse_variant is parse_variant
    assert options_from_args(["lag=3", "mode=block", "h=1.5"]) == {"lag": 3, "mode": "block", "h": 1.5}
    assert parse_variant("sofastslam-rm:lag=3,mode=block") == ("sofastslam-rm", options_from_args(["lag=3", "mode=block"]))


_READ = re.compile(r"""(?:options|opts)(?:\.get|\.pop)?[(\[]\s*["'](\w+)["']""")


def _keys_read(cls: type) -> set[str]:
    """Option keys read in the modules of ``cls`` and its bases inside ``estimators``."""
    mods = {sys.modules[c.__module__] for c in cls.__mro__ if c.__module__.startswith("estimators.")}
    return {k for m in mods for k in _READ.findall(inspect.getsource(m))}


def test_listed_keys_are_the_keys_the_estimators_read() -> None:
    assert set(ESTIMATOR_OPTIONS) == set(estimator_names())
    for name in estimator_names():
        read = _keys_read(estimator_class(name))
        if name == "sofastslam-islands":  # the other options go to every island, a SOFastSLAM
            read |= _keys_read(estimator_class("sofastslam"))
        assert set(ESTIMATOR_OPTIONS[name]) == read, name
