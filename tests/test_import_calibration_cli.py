"""`sofastslam import mrclam --command-calibration A,B,C` reaches the importer (docs/real-data.md):
v' = A v, omega' = B omega + C on every command, and a malformed value is refused by name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from clients.importers import import_mrclam
from service.mcaplog import read_log, sequence_from_log

MRCLAM = Path(__file__).parent / "data" / "mrclam"


def test_calibration_flag_scales_every_command(tmp_path: Path) -> None:
    raw = import_mrclam(MRCLAM, 1).sequence
    out = tmp_path / "cal.mcap"
    assert main(["import", "mrclam", str(MRCLAM), "--robot", "1", "--command-calibration", "0.9,0.8,-0.01", "-o", str(out)]) == 0
    cal = sequence_from_log(read_log(out))
    np.testing.assert_array_equal(cal.control_stamps_ns, raw.control_stamps_ns)
    np.testing.assert_allclose(cal.controls[:, 0], 0.9 * raw.controls[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.controls[:, 1], 0.8 * raw.controls[:, 1] - 0.01, rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", ["1,2", "1,nan,0", "a,b,c"])
def test_calibration_flag_refuses_malformed_values(tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["import", "mrclam", str(MRCLAM), "--robot", "1", "--command-calibration", bad, "-o", str(tmp_path / "x.mcap")])
    assert "--command-calibration: expected 3 comma-separated" in capsys.readouterr().err
