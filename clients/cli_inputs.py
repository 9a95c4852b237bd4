"""The input files of the CLI's commands: errors as one line that names the file and what was expected.

``clients/cli.py`` prints a ``ValueError`` or ``OSError`` as ``sofastslam COMMAND: error: TEXT`` and exits 2;
these helpers make ``TEXT`` start with the file as the user typed it (docs/cli.md, "Errors"). Written by
hand: argparse's ``FileType`` opens files at parse time (a leaked handle per file, no "expected" text).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from estimators.sequence import Sequence

__all__ = ["require_file", "named", "require_controls"]


def require_file(path: str | Path, expected: str = "an MCAP log") -> Path:
    """``path`` as a :class:`Path` when it is a regular file; else ``ValueError`` naming it and ``expected``."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{path}: a folder; expected {expected} (a file)")
    if not p.is_file():
        raise ValueError(f"{path}: no such file; expected {expected}")
    return p


def named(path: str | Path, exc: BaseException) -> ValueError:
    """``exc``'s text as a ``ValueError`` that starts with ``path`` as given (a leading bare file name is replaced)."""
    text = str(exc)
    for prefix in (str(path), str(Path(path))):
        if text.startswith(f"{prefix}:"):
            return ValueError(text)
    name = Path(path).name  # readers that must not show server paths name the file only
    if text.startswith(f"{name}:"):
        text = text[len(name) + 1 :].lstrip()
    return ValueError(f"{path}: {text}")


def require_controls(path: str | Path, seq: Sequence, what: str = "to run an estimator") -> None:
    """Refuse a log without controls (e.g. an unfinished file cut before its first chunk), naming ``path``."""
    if seq.n_controls == 0:
        raise ValueError(f"{path}: the log has no /control messages; expected at least one control {what}")
