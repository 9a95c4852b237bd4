"""The floor of the live service's CPU flat out: what any service must spend outside the estimator.

``python -m clients.bench_floor``: the fast test of ``sofastslam bench-service`` (the paper's world,
one robot, truth in the stream, batch samples of up to 64 messages: clients/cmd_bench_service.py) with
everything a service does *between* the Zenoh sample and the disk taken away except three steps that
the product's contract makes unavoidable (docs/live-performance.md, "The floor"):

1. **decode**: every batch sample decoded and checked strictly into the estimator's numbers, each
   member's JSON kept as received (:func:`service.messages_columnar.decode_batches`, the service's
   own decoder: msgspec, one pass into Structs and one into raw slices);
2. **estimate JSON**: one ``/slam/estimate`` JSON a filter update (docs/recording.md), formatted as
   the service formats it (:func:`service.session_pose.pose_json_run`: one template a run, the floats'
   texts from one msgspec call), from the offline run's own mean poses;
3. **records**: one MCAP message record per input message and per update, in chunks of the
   recorder's size, compressed as the recorder compresses them
   (:class:`service.mcaplog_writer.LogWriter` with the writer process's bulk add,
   :func:`service.recorder_fast.install_fast_add_message`: the same bytes as the mcap library's).

No Zenoh, no session, no reorder buffer, no second process, no live pose, no map, no Foxglove view:
each step is run alone, in this process, back to back, best of ``--repeat``, beside the offline run
(``estimators.runner.run_sequence`` after ``warm_up``, as ``bench-service`` times it) measured in the
same loop. Prints each step's CPU, their sum over the offline CPU (the floor's share outside the
estimator) and ``1 + sum``: no service that decodes, records and formats what the contract says can
use less than that multiple of the offline run's CPU. Issue 17's target of 1.5x leaves 0.5x of the
offline run for everything outside the estimator.
"""

from __future__ import annotations

import argparse
import io
import time
from bisect import bisect_right
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

#: the recording contracts :func:`measure` compares (``samples`` is not the project's: for comparison only)
CONTRACTS = ("messages", "samples")
BATCH_TOPIC = "/batch"

__all__ = ["CONTRACTS", "epoch_jsons", "FastTestData", "FloorResult", "fast_test_data", "estimate_jsons", "records_file", "writer_process_add", "update_stamps", "measure",
           "report", "main"]


@dataclass(frozen=True)
class FastTestData:
    """The fast test's stream: batch samples as published, every input's topic, stamp and JSON in stream
    order, and the sequence and config the offline run takes."""

    payloads: list[bytes]
    #: each sample's stamp (its last member's)
    sample_stamps: list[int]
    topics: list[str]
    stamps: list[int]
    raws: list[bytes]
    cfg: Any
    seq: Any
    robot_id: str


@dataclass(frozen=True)
class FloorResult:
    """CPU seconds (best of the repeats) of the offline run and of each floor step; counts."""

    offline_s: float
    decode_s: float
    estimate_json_s: float
    records_s: float
    messages: int
    updates: int
    samples: int
    compression: str
    file_bytes: int
    contract: str = "messages"
    records: int = 0

    @property
    def outside_s(self) -> float:
        """The three steps together: the least CPU outside the estimator."""
        return self.decode_s + self.estimate_json_s + self.records_s

    @property
    def floor_ratio(self) -> float:
        """(offline + the three steps) / offline."""
        return (self.offline_s + self.outside_s) / self.offline_s


def fast_test_data(particles: int = 100, estimator: str = "sofastslam", batch: int = 64, loops: int = 1,
                   robot_id: str = "floor") -> FastTestData:
    """The fast test's messages (``bench-service``'s: seed 0, filter seed 1, truth on), in batch samples
    of at most ``batch`` consecutive messages (``batch_payload``, as ``publish_messages`` sends them when
    they are due together: flat out, every message is)."""
    from clients.cmd_bench_service import _messages
    from clients.simulator import SimConfig, simulate
    from service.messages import TrueMap
    from service.messages_batch import batch_payload
    from service.recorder_channels import INPUT_TOPICS

    if not 1 <= batch <= 64:
        raise ValueError(f"batch: expected 1..64 messages a sample, got {batch}")
    cfg, seq = simulate(SimConfig(seed=0, loops=loops))
    cfg = cfg.model_copy(update={"estimator": estimator, "particles": particles, "seed": 1})
    msgs = _messages(cfg, seq, robot_id, True, None)
    body = [(m, m.to_json()) for m in msgs[1:] if not isinstance(m, TrueMap)]
    topic_of = {model: topic for topic, model in INPUT_TOPICS.items()}
    payloads = [batch_payload(body[i:i + batch]) for i in range(0, len(body), batch)]
    sample_stamps = [body[min(i + batch, len(body)) - 1][0].stamp_ns for i in range(0, len(body), batch)]
    return FastTestData(payloads, sample_stamps, [topic_of[type(m)] for m, _ in body], [m.stamp_ns for m, _ in body],
                        [raw for _, raw in body], cfg, seq, robot_id)


def _best(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeat):
        c0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - c0)
    return best, out


def estimate_jsons(data: FastTestData, mean_poses: np.ndarray, epoch_poses: np.ndarray) -> list[bytes]:
    """Every update's ``/slam/estimate`` JSON in update order, as the service formats them
    (docs/recording.md): the controls between two epochs as one run (:func:`service.session_pose.pose_json_run`),
    each epoch alone (``pose_json``); stamps, seqs, update indices, counts and poses the stream's and the
    offline run's. The covariance is ``null`` and the tracking state fixed: the shortest records, so a lower
    bound of the formatting's cost (the service's carry the last epoch's covariance, 9 numbers)."""
    from service.session_pose import pose_head, pose_json, pose_json_run

    seq = data.seq
    head = pose_head(data.robot_id)
    c_stamps = np.asarray(seq.control_stamps_ns).tolist()
    e_stamps = np.asarray(seq.epoch_stamps_ns).tolist()
    cx, cy, ct = (mean_poses[:, k].tolist() for k in range(3))
    ex, ey, et = (epoch_poses[:, k].tolist() for k in range(3))
    nc = len(c_stamps)
    out: list[bytes] = []
    i = ui = 0
    for e, es in enumerate(e_stamps + [None]):
        j = nc if es is None else bisect_right(c_stamps, es, i)  # a control at an epoch's stamp comes first
        if j > i:
            out += pose_json_run(head, "control", c_stamps[i:j], list(range(i, j)), cx[i:j], cy[i:j], ct[i:j], ui + 1,
                                 i + 1, 1, e, "null", "null", ["tracking"] * (j - i))
            ui += j - i
            i = j
        if es is None:
            return out
        ui += 1
        out.append(pose_json(head, es, ui, "observations", e, ex[e], ey[e], et[e], "null", "null", "tracking", i, e + 1))
    return out


@contextmanager
def writer_process_add() -> Iterator[bool]:
    """Within it, :class:`~service.mcaplog_writer.LogWriter` adds records as the recorder's writer process
    does (:func:`service.recorder_fast.install_fast_add_message`: the bulk add and one kept zstd compressor,
    installed only when they give the library's bytes; yields whether); on leaving, the library's own path
    is put back (the install is meant for the writer process: this one goes on as before)."""
    import mcap.writer as mw

    from service.mcaplog_writer import LogWriter
    from service.recorder_fast import install_fast_add_message

    saved = LogWriter.__dict__["fast_add"], LogWriter.__dict__["fast_add_many"], mw.zstandard
    try:
        yield install_fast_add_message()
    finally:
        LogWriter.fast_add, LogWriter.fast_add_many, mw.zstandard = saved


def records_file(topics: list[str], stamps: list[int], payloads: list[bytes], compression: str) -> bytes:
    """Every record (``payloads[k]`` on ``topics[k]`` at ``stamps[k]``) into one in-memory MCAP file in the
    recorder's chunk size and compression (within :func:`writer_process_add`, by the writer process's bulk
    add, as :func:`measure` times it); the file's bytes."""
    from service.mcaplog_writer import LogWriter
    from service.messages_batch import Batch
    from service.messages import PoseEstimate, SCHEMA_NAMES, schema_bytes
    from service.recorder_channels import _COMPRESSION_TYPES, INPUT_TOPICS

    buf = io.BytesIO()
    w = LogWriter(buf, chunk_size=256 * 1024, compression=_COMPRESSION_TYPES[compression])
    for topic, model in INPUT_TOPICS.items():
        w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
    w.add_channel("/slam/estimate", SCHEMA_NAMES[PoseEstimate], schema_bytes(PoseEstimate))
    if BATCH_TOPIC in topics:
        w.add_channel(BATCH_TOPIC, "sofastslam.Batch", schema_bytes(Batch))
    cid = w.channel_id
    w.write_checked([cid(t) for t in topics], stamps, payloads)
    w.close()
    return buf.getvalue()


def measure(data: FastTestData, repeat: int = 5, compression: str = "zstd", contract: str = "messages") -> FloorResult:
    """The offline run and the three floor steps on ``data`` (see the module docstring). ``contract``:
    ``messages``, today's recording (docs/recording.md: a record per input message and an estimate per
    update); ``samples``, a contract the project does not have, for comparison: a record per received
    sample (its batch JSON, on ``/batch``) and an estimate per observation epoch only."""
    from estimators.base import make_estimator
    from estimators.runner import run_sequence, warm_up
    from service.messages_columnar import decode_batches
    from service.session import filter_config_for

    if compression not in ("zstd", "lz4", "none"):
        raise ValueError(f"compression: expected zstd, lz4 or none, got {compression!r}")
    if contract not in CONTRACTS:
        raise ValueError(f"contract: expected one of {', '.join(CONTRACTS)}, got {contract!r}")
    cfg, seq = data.cfg, data.seq

    def offline() -> Any:
        est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
        warm_up(est, seq)
        c0 = time.process_time()
        run = run_sequence(est, seq, warmup=False)
        return time.process_time() - c0, run

    def decode() -> int:
        n = 0
        for p in data.payloads:
            cb = decode_batches((p,))
            if cb is None:
                raise ValueError("a fast-test sample was not taken by the lane's decoder; expected every one")
            n += cb.members()
        return n

    off_s = float("inf")
    run = None
    for _ in range(repeat):  # the offline run's own CPU (its warm-up excluded), as bench-service times it
        s, run = offline()
        off_s = min(off_s, s)
    dec_s, n_members = _best(decode, repeat)
    if n_members != len(data.raws):
        raise ValueError(f"decoded {n_members} members; expected the stream's {len(data.raws)}")
    updates = int(seq.n_controls + seq.n_epochs)
    if contract == "messages":
        js_s, jsons = _best(lambda: estimate_jsons(data, run.mean_poses, run.epoch_estimates), repeat)
        if len(jsons) != updates:
            raise ValueError(f"built {len(jsons)} estimate records; expected one an update ({updates})")
        # every input, then (as the recorder holds them) each update's estimate
        topics = data.topics + ["/slam/estimate"] * updates
        stamps = data.stamps + update_stamps(seq)
        payloads = data.raws + jsons
    else:
        js_s, jsons = _best(lambda: epoch_jsons(data, run.epoch_estimates), repeat)
        topics = [BATCH_TOPIC] * len(data.payloads) + ["/slam/estimate"] * len(jsons)
        stamps = data.sample_stamps + np.asarray(seq.epoch_stamps_ns).tolist()
        payloads = data.payloads + jsons
    with writer_process_add():
        rec_s, blob = _best(lambda: records_file(topics, stamps, payloads, compression), repeat)
    return FloorResult(off_s, dec_s, js_s, rec_s, len(data.raws), updates, len(data.payloads), compression, len(blob),
                       contract, len(payloads))


def epoch_jsons(data: FastTestData, epoch_poses: np.ndarray) -> list[bytes]:
    """The epochs' ``/slam/estimate`` JSON only, as one run (the ``samples`` contract of :func:`measure`)."""
    from service.session_pose import pose_head, pose_json_run

    seq = data.seq
    e_stamps = np.asarray(seq.epoch_stamps_ns).tolist()
    ne = len(e_stamps)
    ex, ey, et = (epoch_poses[:, k].tolist() for k in range(3))
    return pose_json_run(pose_head(data.robot_id), "observations", e_stamps, list(range(ne)), ex, ey, et, 1,
                         int(seq.n_controls), 0, ne, "null", "null", ["tracking"] * ne)


def _update_order(seq: Any) -> np.ndarray:
    """Indices into (controls, then epochs) in update order: by stamp, a control at an epoch's stamp first."""
    c = np.asarray(seq.control_stamps_ns, dtype=np.int64)
    e = np.asarray(seq.epoch_stamps_ns, dtype=np.int64)
    kind = np.concatenate((np.zeros(len(c), np.int8), np.ones(len(e), np.int8)))
    return np.lexsort((kind, np.concatenate((c, e))))


def update_stamps(seq: Any) -> list[int]:
    """Each update's stamp in update order (a control at an epoch's stamp comes first)."""
    both = np.concatenate((np.asarray(seq.control_stamps_ns, dtype=np.int64), np.asarray(seq.epoch_stamps_ns, dtype=np.int64)))
    return both[_update_order(seq)].tolist()


def report(r: FloorResult) -> str:
    """The figures as printed."""
    off = r.offline_s
    what = ("today's contract: a record per message, an estimate per update" if r.contract == "messages" else
            "NOT the project's contract, for comparison: a record per sample, an estimate per epoch")
    lines = [
        f"floor of the fast test: {r.messages} messages in {r.samples} samples, {r.updates} updates; "
        f"CPU best of the repeats, one process; {what} ({r.records} records)",
        f"  offline run (the estimator)          {off:7.3f} s   1.00x",
        f"  decode, strict, raw kept             {r.decode_s:7.3f} s   {r.decode_s / off:.2f}x   "
        f"{r.decode_s / r.messages * 1e6:.2f} us a message",
        f"  /slam/estimate JSON                  {r.estimate_json_s:7.3f} s   {r.estimate_json_s / off:.2f}x   "
        f"{r.estimate_json_s / r.updates * 1e6:.2f} us an update of the stream",
        f"  MCAP records ({r.compression}, {r.file_bytes / 1e6:.2f} MB)        {r.records_s:7.3f} s   "
        f"{r.records_s / off:.2f}x   {r.records_s / max(r.records, 1) * 1e6:.2f} us a record",
        f"  outside the estimator, at least      {r.outside_s:7.3f} s   {r.outside_s / off:.2f}x   "
        f"(the 1.5x target leaves 0.50x)",
        f"  floor: (offline + decode + JSON + records) / offline = {r.floor_ratio:.2f}x",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.bench_floor", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="repetitions of each step; best kept (default %(default)s)")
    p.add_argument("--particles", type=int, default=100, help="particles (default %(default)s)")
    p.add_argument("--estimator", default="sofastslam", help="estimator (default %(default)s)")
    p.add_argument("--batch", type=int, default=64, help="messages a sample, 1..64 (default %(default)s)")
    p.add_argument("--compression", default="zstd", help="zstd, lz4 or none, comma-separated (default %(default)s)")
    p.add_argument("--contract", default="messages",
                   help="messages (the project's recording) or samples (for comparison only), comma-separated "
                        "(default %(default)s)")
    a = p.parse_args(argv)
    data = fast_test_data(a.particles, a.estimator, a.batch)
    for contract in a.contract.split(","):
        for comp in a.compression.split(","):
            print(report(measure(data, a.repeat, comp, contract)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
