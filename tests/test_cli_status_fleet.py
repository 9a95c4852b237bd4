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


def _status() -> dict:
    from clients.cmd_status import STATUS_FIELDS

    s = dict.fromkeys(STATUS_FIELDS)
    s.update(robot_id="sim", estimator="sofastslam", particles=100, default_config=False, state="tracking",
             state_reason="", closed=False, controls_processed=1, observations_processed=0, truth_received=0,
             pending=0, queue_bytes=0, rejected={}, dropped={}, late={}, seq_gaps={}, dt_capped=0,
             observations_before_control=0, diverged=0, config_errors=0, time_jump_back=0, crosscheck_checks=0)
    return s


def test_the_cross_check_line_says_whether_it_is_off_or_waiting() -> None:
    from clients.cmd_status import _crosscheck_enabled, status_lines
    from clients.http_lite import ApiError

    def line(on):  # noqa: ANN001, ANN202
        return next(x for x in status_lines(_status(), on) if x.startswith("cross-check"))

    assert line(False).endswith("off in this service (serve --crosscheck-every 0, or recording off)")
    assert line(True).endswith("on, no report yet (the first check has not finished)")
    assert line(None).endswith("no report yet (off, or the first check has not finished)")
    assert _crosscheck_enabled(lambda path: {"enabled": False}, "sim") is False
    assert _crosscheck_enabled(lambda path: {"enabled": True}, "sim") is True

    def elsewhere(path: str) -> dict:
        raise ApiError(404, "robot 'sim' runs on fleet instance 'a', not here", "GET", path)

    assert _crosscheck_enabled(elsewhere, "sim") is None
