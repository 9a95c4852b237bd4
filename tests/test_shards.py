"""Shards of one service (docs/fleet.md "Shards"): the hash, the filters the fleet announces, and the
ingest's counting of other shards' robots, summed exactly once over the shards (no processes here;
tests/test_shards_procs.py runs ``serve --shards 2``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from _live import CHANNEL, scenario, stream
from service.fleet_keys import RobotFilter, ShardFilter, ShardParentFilter, member_filter, shard_of
from service.ingest import Ingest, combine_accounting
from service.manager import SessionManager
from service.options import SessionOptions
from service.shards import sum_ingest

ROOT = Path(__file__).resolve().parent.parent


def test_shard_of_is_crc32_mod_k_and_the_same_in_every_process() -> None:
    # zlib.crc32: alpha 3504355690, beta 2408645731, r4 2103770430 (not Python's salted hash)
    assert [shard_of(r, 2) for r in ("alpha", "beta", "r4")] == [0, 1, 0]
    assert [shard_of(r, 3) for r in ("alpha", "beta", "r4")] == [3504355690 % 3, 2408645731 % 3, 2103770430 % 3]
    code = "from service.fleet_keys import shard_of; print([shard_of(f'r{i}', 5) for i in range(20)])"
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                           env=dict(os.environ, PYTHONHASHSEED=str(seed), PYTHONPATH=str(ROOT))).stdout
            for seed in (1, 2)}
    assert outs == {str([shard_of(f"r{i}", 5) for i in range(20)]) + "\n"}
    with pytest.raises(ValueError, match="count >= 1"):
        shard_of("a", 0)


def test_filters_announced_by_shards_read_back_and_are_disjoint() -> None:
    shards = [ShardFilter(i, 3) for i in range(3)]
    back = [member_filter(f.chunk) for f in shards]
    assert [(b.index, b.count) for b in back] == [(0, 3), (1, 3), (2, 3)]  # type: ignore[union-attr]
    ids = [f"robot-{i}" for i in range(60)]
    for rid in ids:  # every robot on exactly one shard, the one its hash names
        assert [f.matches(rid) for f in back] == [shard_of(rid, 3) == i for i in range(3)]
        assert [f.foreign(rid) for f in back] == [shard_of(rid, 3) != i for i in range(3)]
    assert not ShardFilter(0, 1).foreign("anything") and ShardFilter(0, 1).matches("anything")
    assert not ShardFilter(0, 2).matches("not an id!")  # only robot ids are taken
    parent = member_filter(ShardParentFilter(3).chunk)
    assert isinstance(parent, ShardParentFilter) and not any(parent.matches(r) for r in ids)
    assert isinstance(member_filter("fleet-a-*"), RobotFilter)
    with pytest.raises(ValueError):
        ShardFilter(2, 2)


class _ShardGate:
    """The ingest gate of a shard without Zenoh (FleetMember's rules for a ShardFilter, no tokens)."""

    subscription = "sofastslam/robots/**"

    def __init__(self, f: ShardFilter) -> None:
        self.f = f

    def foreign(self, robot_part: str) -> bool:
        return self.f.foreign(robot_part)

    def passive_reason(self, robot_id: str) -> str | None:
        return None if self.f.matches(robot_id) else "fleet_not_owned"

    def claim(self, robot_id: str, *, config: bool) -> str | None:
        return self.passive_reason(robot_id)

    def release(self, robot_id: str) -> None:
        pass


def test_every_message_is_counted_once_over_the_shards() -> None:
    """Two shards hear the same messages (every robot's, plus a key with an invalid robot id and an unknown
    channel): each robot gets a session only on its shard, the other counts it ``other_shard``, and the
    sum (service.shards.sum_ingest) counts every message once with the accounting identity holding."""
    robots = ["alpha", "beta", "r4", "r0"]  # shards 0, 1, 0, 1
    sent: list[tuple[str, bytes]] = []
    for i, rid in enumerate(robots):
        cfg, seq = scenario(rid, seed=i, n_controls=40, particles=5)
        for m in stream(cfg, seq, include_truth=False):
            sent.append((f"sofastslam/robots/{rid}/{CHANNEL.get(type(m), 'config')}", m.to_json()))
    sent += [("sofastslam/robots/bad id/control", b"{}"), ("sofastslam/robots/alpha/nope", b"{}")]
    answers = []
    managers = []
    try:
        for k in range(2):
            mgr = SessionManager(None, None, SessionOptions(record=False, publish=False))
            managers.append(mgr)
            ing = Ingest(None, mgr)
            ing.set_gate(_ShardGate(ShardFilter(k, 2)))
            for key, payload in sent:
                ing.handle(key, payload)
            assert ing.wait_idle(300) and mgr.wait_idle(300) and ing.wait_idle(300)
            assert sorted(mgr.robot_ids()) == sorted(r for r in robots if shard_of(r, 2) == k)
            stats = ing.stats()
            acc = combine_accounting(stats, mgr.accounting())
            assert acc["handled"] == sum(v for key, v in acc.items() if key != "handled")  # per shard too
            answers.append({"stats": stats, "accounting": acc})
            ing.close()
        assert answers[0]["stats"]["other_shard"] + answers[1]["stats"]["other_shard"] == len(sent)
        stats, acc = sum_ingest(answers)
        assert stats["received"] == len(sent) and acc["handled"] == len(sent)
        assert acc["handled"] == sum(v for key, v in acc.items() if key != "handled")
        assert "other_shard" not in stats and "ingest:other_shard" not in acc
        assert acc["ingest:rejected:invalid_robot_id"] == 1  # counted by one shard, not both
        assert acc["rejected:unknown_channel"] == 1
    finally:
        for mgr in managers:
            mgr.close()


def _serve_setup(*argv: str, env: dict[str, str] | None = None) -> tuple[object, list]:
    from clients.cli import build_parser
    from clients.cmd_serve import config_from_args
    from clients.serve_shards import shards_setup

    args = build_parser().parse_args(["serve", *argv])
    return shards_setup(args, config_from_args(args))


def test_serve_shards_flag_config_and_refusals(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("SOFASTSLAM_SHARDS", raising=False)
    base = ("--data-dir", str(tmp_path), "--zenoh-listen", "tcp/127.0.0.1:17999")
    config, extras = _serve_setup(*base)
    assert extras == [] and config.zenoh_listen == ("tcp/127.0.0.1:17999",)  # one shard: today's service
    config, extras = _serve_setup(*base, "--shards", "2")
    assert len(extras) == 1 and config.zenoh_overrides[0] == 'mode:"router"'
    assert config.zenoh_listen[0] == "tcp/127.0.0.1:17999" and config.zenoh_listen[1].startswith("tcp/127.0.0.1:")
    assert not config.session_options.record  # the parent records nothing: the shards do
    monkeypatch.setenv("SOFASTSLAM_SHARDS", "3")
    assert len(_serve_setup(*base)[1]) == 1
    for bad in ("0", "x", "65"):
        with pytest.raises(ValueError, match=r"--shards \(\$SOFASTSLAM_SHARDS\)"):
            _serve_setup(*base, "--shards", bad)
    monkeypatch.delenv("SOFASTSLAM_SHARDS")
    for flags, named in ((("--demo",), "--demo"), (("--robots", "a-*"), "--robots"), (("--token", "t"), "--token"),
                         (("--cfg", 'mode:"client"'), "--cfg mode")):
        with pytest.raises(ValueError, match=f"--shards with {named}"):
            _serve_setup(*base, "--shards", "2", *flags)
