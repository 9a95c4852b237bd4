"""Helpers of the fleet tests (tests/test_fleet*.py): short robot streams and REST polling."""

from __future__ import annotations

from typing import Any

#: a wait on a live session allows a cold numba compile on a busy machine
COLD = 300.0


def robot_messages(robot_id: str, seed: int, steps: int = 240, particles: int = 20) -> list[Any]:
    """The start of a run of the paper's world as ``robot_id``: its RunConfig, then ``steps`` data messages in
    stream order."""
    from clients.simulator import SimConfig, simulate
    from service.mcaplog import messages_from_sequence

    cfg, seq = simulate(SimConfig(robot_id=robot_id, seed=seed, loops=1))
    cfg = cfg.model_copy(update={"particles": particles, "seed": 100 + seed})
    msgs = list(messages_from_sequence(cfg, seq, include_truth=False))
    return msgs[: 1 + steps]


def counts(messages: list[Any]) -> tuple[int, int]:
    """(controls, observation epochs) of a stream made by :func:`robot_messages`."""
    from service.messages import Control, Observations

    return (sum(isinstance(m, Control) for m in messages), sum(isinstance(m, Observations) for m in messages))
