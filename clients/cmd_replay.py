"""``sofastslam replay run.mcap``: stream a log over Zenoh to a running service."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from clients.publish import DEFAULT_BATCH, add_publish_arguments, open_client_session, publish_messages, security_from_args
from clients.cli_inputs import require_file
from service.mcaplog import iter_messages_in_order, read_log

if TYPE_CHECKING:
    from service.zenoh_security import ZenohSecurity

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="stream an MCAP log over Zenoh to a sofastslam service (config first)",
        description="Publish a log's config, true map, controls, observations and truth on "
        "sofastslam/robots/<id>/..., real time by default; waits until the service has handled every message.",
    )
    p.add_argument("log", help="MCAP log (sofastslam format)")
    p.add_argument("--json", action="store_true", help="print the publication and the service's SessionStatus as JSON")
    p.add_argument("--no-truth", action="store_true", help="do not publish the truth channels")
    add_publish_arguments(p)
    p.set_defaults(func=run)


def main(path: str | Path, *, robot: str | None, rate: float, connect: list[str] | None,
         zenoh_config: str | None = None, overrides: list[str] = (), include_truth: bool = True,  # type: ignore[assignment]
         wait_timeout: float = 60.0, security: "ZenohSecurity | None" = None, as_json: bool = False,
         batch: int = DEFAULT_BATCH) -> int:
    lg = read_log(require_file(path))
    if lg.config is None:
        raise ValueError(f"{path}: no /config in the log; expected a sofastslam log")
    if not lg.controls:
        raise ValueError(f"{path}: the log has no /control messages; expected at least one control to replay")
    msgs = iter_messages_in_order(lg)
    if not include_truth:
        from service.messages import GroundTruth, TrueMap

        msgs = (m for m in msgs if not isinstance(m, (GroundTruth, TrueMap)))
    with open_client_session(connect, config_file=zenoh_config, overrides=overrides, security=security) as zs:
        res = publish_messages(zs, msgs, robot_id=robot, rate=rate, wait_timeout=wait_timeout, batch=batch)
    st = res.status
    if as_json:
        print(json.dumps({"robot_id": res.robot_id, "messages": res.sent_data, "wall_s": res.wall_s,
                          "status": None if st is None else st.model_dump(mode="json")}, indent=2))
        return 0
    print(
        f"replayed {res.sent_data} messages as robot {res.robot_id} in {res.wall_s:.2f} s"
        + (f"; service processed {st.controls_processed} controls, {st.observations_processed} observation epochs"
           f", state {st.state}" if st is not None else ""),
        file=sys.stdout,
    )
    if st is not None and (st.rejected or st.dropped or st.late):
        print(f"rejected {st.rejected} dropped {st.dropped} late {st.late}", file=sys.stdout)
    return 0


def run(args: argparse.Namespace) -> int:
    return main(
        args.log,
        robot=args.robot,
        rate=args.rate,
        connect=args.zenoh_connect,
        zenoh_config=args.zenoh_config,
        overrides=args.cfg,
        include_truth=not args.no_truth,
        wait_timeout=args.wait_timeout,
        security=security_from_args(args),
        as_json=args.json,
        batch=getattr(args, "batch", DEFAULT_BATCH),
    )
