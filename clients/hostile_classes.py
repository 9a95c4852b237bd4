"""The hostile message classes: each a function ``(draw, ctx) -> list[Hostile]`` (see the table
and the targets in ``clients/hostile.py``). A class's draws depend only on the values drawn,
never on ``ctx`` (hypothesis replays an example and needs the same draws); ``ctx`` only fills in
values (recent seqs, the processed stamp, stamps of the other robots).

This module gathers them from their modules, one job each:

- ``clients/hostile_templates.py``: the hostile values, message templates, config helper;
- ``clients/hostile_own.py``: the classes on the valid robot's keys (invalid messages and no-ops;
  docs/messages.md "Bounds", "Strict types", "Batches"; docs/limits.md "The limits");
- ``clients/hostile_other.py``: the classes on other robots' keys, odd ids and odd keys
  (docs/messages.md "Robot ids").
"""

from __future__ import annotations

from clients.hostile_other import bad_config_other, data_other, junk_other, odd_key, odd_robot_id, restart_burst
from clients.hostile_own import (
    bad_batch, bad_config_own, bad_json, big_junk, duplicate, huge_number, huge_stamp, late, missing_field,
    non_finite, oversize, oversize_map, unknown_channel, unknown_field, wrong_shape, wrong_type,
)
from clients.hostile_templates import (
    BAD_JSON, HUGE_INTS, HUGE_TEXT, NON_FINITE_TEXT, ODD_FLOATS, ODD_KEYS, ODD_ROBOT_IDS, UNKNOWN_CHANNELS,
    WRONG_TYPE_TEXT,
)

__all__ = [
    "non_finite",
    "huge_number",
    "huge_stamp",
    "wrong_type",
    "unknown_field",
    "missing_field",
    "wrong_shape",
    "bad_json",
    "bad_batch",
    "oversize",
    "big_junk",
    "oversize_map",
    "unknown_channel",
    "bad_config_own",
    "duplicate",
    "late",
    "odd_robot_id",
    "odd_key",
    "bad_config_other",
    "restart_burst",
    "data_other",
    "junk_other",
    "ODD_ROBOT_IDS",
    "ODD_KEYS",
    "UNKNOWN_CHANNELS",
    "NON_FINITE_TEXT",
    "HUGE_TEXT",
    "HUGE_INTS",
    "WRONG_TYPE_TEXT",
    "ODD_FLOATS",
    "BAD_JSON",
]
