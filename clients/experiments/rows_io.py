"""Rows on disk: the results CSV (written and read back with its types) and JSON-ready values."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from clients.experiments.plan import CSV_COLUMNS, Row
from clients.experiments.stats import Interval, PairedDifference

__all__ = ["write_csv", "read_rows", "jsonable"]


def _cell(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else "nan"  # numpy 2's repr of np.float64 names the type
    return "" if v is None else str(v)


def write_csv(path: Path, rows: list[Row]) -> None:
    extra = sorted({k for r in rows for k in r} - set(CSV_COLUMNS))
    cols = list(CSV_COLUMNS) + extra
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])


_INT_COLUMNS = {"particles", "seed", "n_controls", "n_epochs", "loops"}
_STR_COLUMNS = {"experiment", "setting", "estimator", "status", "error"}


def read_rows(path: str | Path) -> list[Row]:
    """Rows of a results CSV with their types back (floats, ints, bools)."""
    rows = []
    with open(path, newline="") as f:
        for rec in csv.DictReader(f):
            r: Row = {}
            for k, v in rec.items():
                if k in _STR_COLUMNS:
                    r[k] = v
                elif k == "diverged":
                    r[k] = v == "true"
                elif k in _INT_COLUMNS:
                    r[k] = int(v) if v else 0
                else:
                    try:
                        r[k] = float(v)
                    except ValueError:
                        r[k] = v
            rows.append(r)
    return rows


def jsonable(obj: Any) -> Any:
    if isinstance(obj, (Interval, PairedDifference)):
        return jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    return obj
