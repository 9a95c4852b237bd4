"""``--json`` on the file-writing commands (simulate, export): one JSON object on stdout whose counts are
those of the file written (read back independently)."""

from __future__ import annotations

import json
from pathlib import Path

from clients.cli import main
from service.mcaplog import read_sequence


def test_simulate_and_export_json_describe_what_they_wrote(tmp_path: Path, capsys) -> None:
    log = tmp_path / "one.mcap"
    assert main(["simulate", "--loops", "1", "--seed", "3", "-o", str(log), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    seq = read_sequence(log)
    assert out["output"] == str(log)
    assert (out["controls"], out["epochs"], out["observations"]) == (seq.n_controls, seq.n_epochs, seq.n_observations)
    assert out["duration_s"] == seq.duration_s()

    tum = tmp_path / "truth.txt"
    assert main(["export", str(log), "--tum", str(tum), "--which", "truth", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    lines = [ln for ln in tum.read_text().splitlines() if ln and not ln.startswith("#")]
    assert out == {"output": str(tum), "which": "truth", "poses": len(lines)} and len(lines) == seq.n_controls
