"""The recorder's writer process's CPU on a recorded run: ``python -m clients.bench_writer``.

1. **capture** (``--capture FILE``): runs the fast test's stream (the paper's world, one loop,
   SOFastSLAM with 100 particles, truth included, batches of 64 as ``bench-service`` publishes
   them) through an in-process :class:`service.manager.SessionManager` that records, and keeps
   every ``("items", rid, batch)`` message the service sends its writer process, pickled as it
   goes over the socket. The writer process itself runs as usual (its file is discarded).
2. **measure** (default): feeds those pickled messages, ``--repeat`` times, to the writer's own
   loop code in this process (``pickle.loads`` and :meth:`service.recorder_writer._Writer.items`
   into a fresh file, the fast paths installed as the writer process installs them), and prints
   the CPU (``time.process_time``) per run: the best, the median, and per input message.
   ``--profile`` adds a cProfile table of one more run (top functions by own time). ``--estimates``
   gives the ``run`` items the estimates' JSON the session builds when someone subscribes to ``.../poses``
   (as in ``bench-service``); ``--compression zstd,lz4,none`` measures each chunk compression, run by run.
3. **many recordings at real time** (``--robots N``): the writer process itself, fed N robots' real-time
   item streams captured from ``clients.bench_inprocess`` (``clients/bench_writer_fleet.py``); ``--base DIR``
   runs another checkout's writer in turn for a before/after ratio and ``--check`` compares their files.

What is measured is the writer's work on the service's real items; the socket's own cost is
not (a ``recv`` of a few bytes per batch). Figures: docs/live-performance.md, docs/recording.md.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pickle
import pstats
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any


def capture(out: Path, *, particles: int = 100, batch: int = 64, loops: int = 1) -> dict[str, int]:
    """Run the fast test's stream in process and pickle the writer's item messages to ``out``."""
    from clients.simulator import SimConfig, simulate
    from service.ingest_core import Ingest
    from service.manager import SessionManager
    from service.mcaplog import messages_from_sequence
    from service.messages import RunConfig
    from service.messages_batch import batch_payload
    from service.options import SessionOptions
    from service.recorder_proc import WriterProcess

    cfg, seq = simulate(SimConfig(seed=0, loops=loops))
    cfg = cfg.model_copy(update={"estimator": "sofastslam", "particles": particles, "seed": 1, "robot_id": "w"})
    msgs = list(messages_from_sequence(cfg, seq, include_truth=True))
    sent: list[bytes] = []
    original = WriterProcess.send

    def keep(self: Any, msg: tuple[Any, ...]) -> None:
        if msg and msg[0] == "items":
            sent.append(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        original(self, msg)

    WriterProcess.send = keep  # type: ignore[method-assign]
    try:
        with tempfile.TemporaryDirectory(prefix="bench-writer-") as d:
            with SessionManager(None, d, SessionOptions()) as m:
                ingest = Ingest(None, m)
                key = "sofastslam/robots/w/"
                assert isinstance(msgs[0], RunConfig)
                ingest.handle(key + "config", msgs[0].to_json())
                ingest.wait_idle(120)
                pending: list[tuple[Any, bytes]] = []
                names = {"Control": "control", "Observations": "observations", "GroundTruth": "truth"}
                for msg in msgs[1:]:
                    if type(msg).__name__ == "TrueMap" or batch == 1:
                        if pending:
                            ingest.handle(key + "batch", batch_payload(pending))
                            pending = []
                        ch = "truth/map" if type(msg).__name__ == "TrueMap" else names[type(msg).__name__]
                        ingest.handle(key + ch, msg.to_json())
                        continue
                    pending.append((msg, msg.to_json()))
                    if len(pending) >= batch:
                        ingest.handle(key + "batch", batch_payload(pending))
                        pending = []
                if pending:
                    ingest.handle(key + "batch", batch_payload(pending))
                m.wait_idle(600)
    finally:
        WriterProcess.send = original  # type: ignore[method-assign]
    with open(out, "wb") as fh:
        pickle.dump({"inputs": len(msgs), "messages": sent}, fh, protocol=pickle.HIGHEST_PROTOCOL)
    items = sum(len(pickle.loads(b)[2]) for b in sent)
    return {"inputs": len(msgs), "batches": len(sent), "items": items}


def replay(messages: list[bytes], path: Path, compression: str = "zstd") -> float:
    """Feed the pickled item messages to the writer's loop code into a new file at ``path``; CPU seconds."""
    from service.recorder_writer import _Writer

    w = _Writer(conn=None)
    c0 = time.process_time()
    w.request(("open", None, 1, str(path), 1.0, 256 * 1024, compression))
    f = w.files[1]
    loads, items = pickle.loads, w.items
    for raw in messages:
        msg = loads(raw)
        items(msg[1], msg[2])
        if f.dirty and f.next_flush <= time.monotonic():
            f.flush()
    w.request(("close", None, 1))
    return time.process_time() - c0


def with_estimates(raw: bytes) -> bytes:
    """A pickled item message whose ``run`` items carry their estimates' JSON (``ests``), built as the session
    builds them for a subscriber of ``.../poses`` (service/session_pose.py: ``pose_json_run``)."""
    from service.session_pose import pose_json_run

    op, rid, items = pickle.loads(raw)
    out = []
    for it in items:
        if it[0] == "run" and it[18] is None:
            (_k, _topic, stamps, _raws, head, trigger, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states,
             _fox, _ests) = it
            it = it[:18] + (pose_json_run(head, trigger, stamps, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp,
                                          states),)
        out.append(it)
    return pickle.dumps((op, rid, out), protocol=pickle.HIGHEST_PROTOCOL)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clients.bench_writer", description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, default=None, metavar="FILE", help="capture the items into FILE and exit")
    ap.add_argument("--items", type=Path, default=Path("/tmp/bench_writer_items.pkl"),
                    help="captured items to measure (default %(default)s; captured first if missing)")
    ap.add_argument("--repeat", type=int, default=5, help="runs measured (default %(default)s)")
    ap.add_argument("--profile", action="store_true", help="print a cProfile table of one more run")
    ap.add_argument("--keep", type=Path, default=None, metavar="FILE", help="keep the last run's MCAP file here")
    ap.add_argument("--estimates", action="store_true",
                    help="run items carry the session's /slam/estimate JSON, as when someone subscribes to "
                         "'.../poses' (bench-service does); built before the clock starts")
    ap.add_argument("--compression", default="zstd",
                    help="comma-separated chunk compressions (zstd, lz4, none), measured in turn, run by run "
                         "(default %(default)s)")
    ap.add_argument("--robots", type=int, default=0,
                    help="measure the writer process at real time with this many recordings (clients/bench_writer_fleet.py)")
    ap.add_argument("--duration", type=float, default=10.0, help="--robots: seconds of stream captured (default %(default)s)")
    ap.add_argument("--fleet-items", type=Path, default=None, metavar="FILE",
                    help="--robots: the captured stream (default /tmp/bench_writer_fleet_N.pkl; captured first if missing)")
    ap.add_argument("--base", type=Path, default=None, metavar="DIR",
                    help="--robots: also run the writer of this checkout (e.g. a git worktree of HEAD), in turn")
    ap.add_argument("--check", action="store_true",
                    help="--robots with --base: compare the files both write from the captured items byte for byte")
    ap.add_argument("--check-every", type=int, default=20,
                    help="--check: a flush every this many item messages of a recording (default %(default)s)")
    args = ap.parse_args(argv)
    if args.robots > 0:
        from clients.bench_writer_fleet import fleet_main

        items = args.fleet_items or Path(f"/tmp/bench_writer_fleet_{args.robots}.pkl")
        return fleet_main(args.robots, args.duration, items, args.base, args.repeat, args.check, args.check_every)
    if args.capture is not None:
        print(capture(args.capture))
        return 0
    if not args.items.exists():
        print("capturing", args.items, capture(args.items))
    from service.recorder_fast import install_fast_add_message, install_fast_message_write

    install_fast_message_write()
    install_fast_add_message()
    with open(args.items, "rb") as fh:
        data = pickle.load(fh)
    messages = data["messages"]
    if args.estimates:
        messages = [with_estimates(m) for m in messages]
    kinds = [c.strip() for c in args.compression.split(",") if c.strip()]
    with tempfile.TemporaryDirectory(prefix="bench-writer-") as d:
        cpus: dict[str, list[float]] = {c: [] for c in kinds}
        sizes: dict[str, int] = {}
        for i in range(args.repeat):
            for c in kinds:  # interleaved: the machine's load changes alike for each
                p = Path(d) / f"run{i}-{c}.mcap"
                cpus[c].append(replay(messages, p, c))
                sizes[c] = p.stat().st_size
                if args.keep is not None and i == args.repeat - 1 and c == kinds[0]:
                    args.keep.write_bytes(p.read_bytes())
                p.unlink()
        for c in kinds:
            best, med = min(cpus[c]), statistics.median(cpus[c])
            print(f"writer CPU over {data['inputs']} inputs ({len(messages)} batches), {c}: best {best:.3f} s, "
                  f"median {med:.3f} s of {args.repeat}; {1e6 * best / data['inputs']:.2f} us an input; "
                  f"file {sizes[c] / 1e6:.2f} MB")
        if args.profile:
            prof = cProfile.Profile()
            prof.enable()
            replay(messages, Path(d) / "prof.mcap", kinds[0])
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(25)
            print(s.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
