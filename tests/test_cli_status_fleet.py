"""``sofastslam status`` without ``--robot`` against a fleet instance: an owner column and the orphaned
robots (clients/cmd_status.py, docs/fleet.md)."""

from __future__ import annotations

from clients.cmd_status import robots_lines

ROW = {"state": "tracking", "closed": False, "estimator": "sofastslam", "default_config": False,
       "controls_processed": 10, "observations_processed": 2, "last_processed_stamp_ns": 1_500_000_000}


def test_a_fleet_listing_shows_owners_and_orphans() -> None:
    robots = [{**ROW, "id": "fa-1", "owner": "a", "local": False}, {**ROW, "id": "fb-1", "owner": "b", "local": True}]
    lines = robots_lines(robots, [{"id": "fa-2", "last_owner": "a", "since_unix_s": 1.0}])
    assert lines[0].split()[-1] == "owner"
    assert lines[-3].split()[0] == "fa-1" and lines[-3].rstrip().endswith(" a")
    assert lines[-2].split()[0] == "fb-1" and lines[-2].rstrip().endswith("b (here)")
    assert lines[-1] == "orphaned: fa-2 (its owner a is gone; a standby takes it at its next config message)"


def test_a_single_service_listing_has_no_owner_column() -> None:
    lines = robots_lines([{**ROW, "id": "sim"}], [])
    assert "owner" not in lines[0] and len(lines) == 2
    assert robots_lines([], [{"id": "x", "last_owner": "a"}]) == [
        "no robots", "orphaned: x (its owner a is gone; a standby takes it at its next config message)"]
