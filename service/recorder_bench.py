"""Figures for recording downloads: ``python -m service.recorder_bench [--mb 100]``.

Records a session-like stream (an input and its estimate per update, a Foxglove pose, a map
with landmarks and path every 50 updates) through a :class:`~service.recorder.Recorder` until
the file holds about ``--mb`` MB, then, on the same live file, times a download two ways:

- old: re-encode every message of the flushed prefix into a new finished file (what
  ``copy_finished_prefix`` did before ``service/mcap_snapshot.py``), then read it: the first
  byte is ready only once the copy is complete;
- new: :meth:`Recorder.snapshot_stream` (flush, the prefix verbatim, then a summary).

Both results are checked to hold the same messages. Prints time to first byte and total.
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from .mcaplog import LogWriter
from .messages import Control, LandmarkEstimate, MapEstimate, RunConfig
from .recorder import Recorder


def _reencode(src: Path, offset: int, dest: Path) -> int:
    """The former snapshot: every message of the first ``offset`` bytes re-encoded into ``dest``."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    n = 0
    with open(src, "rb") as f, LogWriter(dest) as out:
        data = io.BytesIO(f.read(offset))
        try:
            for rec in StreamReader(data, skip_magic=False, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    out.add_channel(rec.topic, schemas[rec.schema_id].name, schemas[rec.schema_id].data, dict(rec.metadata))
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    if ch.topic == "/config":
                        out.write(RunConfig.from_json(rec.data), rec.log_time)
                    else:
                        out.write_raw(ch.topic, rec.log_time, rec.data)
                    n += 1
        except Exception:  # noqa: BLE001 - the prefix ends without a footer
            pass
    return n


def _record(path: Path, mb: float) -> tuple[Recorder, int]:
    rng = np.random.default_rng(0)
    rec = Recorder(path, flush_period_s=1.0)
    rec.write_input(RunConfig(robot_id="bench", seed=1))
    lms = [LandmarkEstimate(id=i, x=float(v[0]), y=float(v[1]), covariance=[0.1, 0.0, 0.0, 0.1])
           for i, v in enumerate(rng.normal(0, 50, (60, 2)))]
    i = 0
    while True:
        for _ in range(5000):
            stamp = 1_000_000 + 25_000_000 * i
            x, y, th = (float(v) for v in rng.normal(0, 10, 3))
            raw = Control(stamp_ns=stamp, seq=i, u=[float(rng.normal(3, 1)), float(rng.normal(0, 0.1))]).to_json()
            est = json.dumps({"robot_id": "bench", "stamp_ns": stamp, "update_index": i, "x": x, "y": y, "theta": th,
                              "covariance": rng.normal(0, 1, 9).tolist()}).encode()
            rec.write_update("/control", stamp, raw, est, x, y, th, True)
            if i % 50 == 0:
                m = MapEstimate(robot_id="bench", stamp_ns=stamp, update_index=i, x=x, y=y, theta=th,
                                covariance=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], n_eff=10.0, particles=100, landmarks=lms)
                rec.write_map(m, rng.normal(0, 10, (200, 3)))
            i += 1
        rec.flush()
        if rec.path.stat().st_size >= mb * 1e6:
            return rec, i


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.recorder_bench", description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=100.0, help="recording size to reach (default %(default)s MB)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rec, updates = _record(Path(d) / "live.mcap", args.mb)
        try:
            size = rec.path.stat().st_size
            print(f"recording: {size / 1e6:.1f} MB, {updates} updates, written in {time.perf_counter() - t0:.1f} s")
            t = time.perf_counter()
            offset = rec.flush()
            n_old = _reencode(rec.path, offset, Path(d) / "old.mcap")
            first_old = time.perf_counter() - t
            with open(Path(d) / "old.mcap", "rb") as f:
                while f.read(1 << 20):
                    pass
            total_old = time.perf_counter() - t
            t = time.perf_counter()
            stream = rec.snapshot_stream()
            blocks = iter(stream)
            first = next(blocks)
            first_new = time.perf_counter() - t
            out = open(Path(d) / "new.mcap", "wb")
            out.write(first)
            for b in blocks:
                out.write(b)
            out.close()
            total_new = time.perf_counter() - t
            with open(Path(d) / "new.mcap", "rb") as f:
                s = make_reader(f, validate_crcs=True).get_summary()
            assert s is not None and s.statistics.message_count == n_old == stream.messages
            print(f"old (re-encode, then send): first byte {first_old:.2f} s, total {total_old:.2f} s, {n_old} messages")
            print(f"new (prefix + summary):     first byte {first_new:.3f} s, total {total_new:.2f} s, "
                  f"{stream.size / 1e6:.1f} MB, same {stream.messages} messages")
        finally:
            rec.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
