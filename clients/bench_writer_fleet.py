"""The recorder's writer process at real time with many recordings: ``python -m clients.bench_writer --robots N``.

1. **capture** (:func:`capture_fleet`): runs ``clients.bench_inprocess`` (N robots of the paper's worlds at
   real time, in process, recording, two maps a second) and keeps every message the service sends its
   writer process, with its time from the first one, as the bytes that went over the socket; and which
   recordings it opened (flush period, chunk size, compression).
2. **measure** (:func:`replay_process`): starts a writer process (``python -m service.recorder_writer FD``)
   of this tree and, with ``--base DIR``, one of another checkout (e.g. ``git worktree add /tmp/w-base
   HEAD``), opens the same recordings in a temporary directory in each, and sends each the captured
   messages at their captured times from this process, side by side (a thread reads their replies and
   notes). Prints each writer process's CPU (``/proc``, user + system) over the stream, in cores and in
   ms of CPU per s a robot, ``--repeat`` times, and the ratio of the two per run (a pause of the
   machine's processes, or its load, changes both alike).
3. **same bytes** (:func:`replay_fixed`, ``--check``): both trees write the captured items into files with
   the flushes at the same items (a ``flush`` request of each recording every ``--check-every`` of its
   item messages, the timed flushes off), each in a fresh interpreter; every file is compared byte for
   byte.

The socket's receive is measured (this is the writer process itself); the service side is not.
Figures: docs/recording.md, "The writer at real time".
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["capture_fleet", "replay_process", "replay_fixed", "compare_trees"]

_SRC = Path(__file__).resolve().parents[1]


def capture_fleet(out: Path, robots: int, duration_s: float) -> dict[str, Any]:
    """Run ``clients.bench_inprocess`` and pickle what its writer process was sent to ``out``."""
    from clients.bench_inprocess import run
    from service.recorder_proc import WriterProcess

    sent: list[tuple[float, bytes]] = []
    opens: dict[int, tuple[float, int, str]] = {}
    original = WriterProcess.send

    def keep(self: Any, msg: tuple[Any, ...]) -> None:
        if msg and msg[0] in ("items", "open"):
            raw = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
            if msg[0] == "open":
                _op, _t, rid, _path, period, chunk, *rest = msg
                opens[rid] = (float(period), int(chunk), rest[0] if rest else "zstd")
            else:
                sent.append((time.perf_counter(), raw))
            if self.dead:
                raise RuntimeError("the writer process died during the capture")
            with self._send_lock:
                self.conn.send_bytes(raw)  # what conn.send sends, pickled once
            return
        original(self, msg)

    WriterProcess.send = keep  # type: ignore[method-assign]
    try:
        figures = run(robots, duration_s)
    finally:
        WriterProcess.send = original  # type: ignore[method-assign]
    t0 = sent[0][0] if sent else 0.0
    data = {"robots": robots, "duration_s": duration_s, "opens": opens,
            "messages": [(t - t0, raw) for t, raw in sent]}
    with open(out, "wb") as fh:
        pickle.dump(data, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return {"robots": robots, "messages": len(sent), "opens": len(opens), "stream_s": round(figures["stream_s"], 2)}


def _command(tree: Path | None) -> list[str]:
    """The writer process's command of ``tree`` (None: this one)."""
    if tree is None:
        return [sys.executable, "-m", "service.recorder_writer"]
    code = (f"import runpy, sys; sys.path.insert(0, {str(tree)!r}); "
            "runpy.run_module('service.recorder_writer', run_name='__main__', alter_sys=True)")
    return [sys.executable, "-c", code]


def replay_process(data: dict[str, Any], trees: list[Path | None], directory: Path) -> list[dict[str, float]]:
    """Send the captured messages at their times to one writer process of each of ``trees`` at once (each
    message to every writer in turn, the order alternating), so that a pause of this machine's processes
    hits all of them alike; each writer's CPU figures."""
    from clients.bench_procs import proc_cpu_s
    from service.recorder_proc import WriterProcess

    notes = [0] * len(trees)
    lock = threading.Lock()

    def on_note(i: int) -> Any:
        def note(_g: Any, kind: str, _key: Any, value: Any) -> None:
            with lock:
                notes[i] += len(value) if kind == "flushes" else kind == "flushed"
        return note

    procs: list[WriterProcess] = []
    try:
        for i, tree in enumerate(trees):
            procs.append(WriterProcess(on_note(i), lambda _g: None, command=_command(tree)))
            for rid, (period, chunk, comp) in data["opens"].items():
                procs[i].call(("open", rid, str(directory / f"w{i}-r{rid}.mcap"), period, chunk, comp), 30.0)
        msgs = data["messages"]
        c0 = [proc_cpu_s(g.pid) or 0.0 for g in procs]
        start = time.perf_counter() + 0.1
        orders = [procs, procs[::-1]]
        for k, (t, raw) in enumerate(msgs):
            wait = start + t - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            for g in orders[k & 1]:
                with g._send_lock:
                    g.conn.send_bytes(raw)
        stream = time.perf_counter() - start
        time.sleep(max(p for p, _c, _z in data["opens"].values()) + 0.2)  # the last timed flushes
        window = time.perf_counter() - start
        c1 = [proc_cpu_s(g.pid) or 0.0 for g in procs]
        for g in procs:
            for rid in data["opens"]:
                g.call(("close", rid), 60.0)
            g.call(("exit",), 30.0)
    finally:
        for g in procs:
            g.wait(30.0)
    out = []
    for i in range(len(trees)):
        cpu = c1[i] - c0[i]
        out.append({"cpu_s": cpu, "cores": cpu / window, "stream_s": stream, "window_s": window,
                    "ms_per_robot_s": 1e3 * cpu / window / max(1, len(data["opens"])), "notes": notes[i]})
    return out


# ------------------------------------------------------------------------------- the same bytes
_FIXED = r"""
import pickle, sys
sys.path.insert(0, sys.argv[1])
from service.recorder_fast import install_fast_add_message, install_fast_message_write
from service.recorder_writer import _Writer
install_fast_message_write(); install_fast_add_message()
data = pickle.load(open(sys.argv[2], "rb")); out = sys.argv[3]; every = int(sys.argv[4])
class Conn:
    def send(self, msg): pass
w = _Writer(Conn())
for rid, (_p, chunk, comp) in data["opens"].items():
    w.request(("open", 0, rid, f"{out}/r{rid}.mcap", 1e9, chunk, comp))
seen = {}
for _t, raw in data["messages"]:
    _op, rid, batch = pickle.loads(raw)
    w.items(rid, batch)
    seen[rid] = seen.get(rid, 0) + 1
    if seen[rid] % every == 0:
        w.request(("flush", 0, rid))
for rid in data["opens"]:
    w.request(("close", 0, rid))
"""


def replay_fixed(items: Path, tree: Path, out: Path, every: int) -> None:
    """Write the captured items with the writer code of ``tree`` into ``out`` (flushes at fixed items)."""
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-c", _FIXED, str(tree), str(items), str(out), str(every)], check=True,
                   env={**os.environ, "PYTHONPATH": ""})


def compare_trees(items: Path, base: Path, every: int = 20) -> tuple[int, list[str]]:
    """Files written by ``base``'s and this tree's writer code from the same items; (files, those that differ)."""
    with tempfile.TemporaryDirectory(prefix="bench-writer-cmp-") as d:
        a, b = Path(d) / "base", Path(d) / "new"
        replay_fixed(items, base, a, every)
        replay_fixed(items, _SRC, b, every)
        names = sorted(p.name for p in a.iterdir())
        if names != sorted(p.name for p in b.iterdir()):
            return len(names), ["(the two trees wrote different file names)"]
        differ = [n for n in names if (a / n).read_bytes() != (b / n).read_bytes()]
        return len(names), differ


def fleet_main(robots: int, duration_s: float, items: Path, base: Path | None, repeat: int, check: bool,
               check_every: int) -> int:
    """``bench_writer --robots N``: capture (if ``items`` is missing), measure, and (``check``) compare bytes."""
    if not items.exists():
        print("capturing", items, capture_fleet(items, robots, duration_s), flush=True)
    with open(items, "rb") as fh:
        data = pickle.load(fh)
    n = len(data["opens"])
    print(f"{n} recordings, {len(data['messages'])} item messages over "
          f"{data['messages'][-1][0] if data['messages'] else 0:.1f} s; load {os.getloadavg()[0]:.2f}", flush=True)
    trees: list[tuple[str, Path | None]] = ([("base", base)] if base is not None else []) + [("this", None)]
    cpu: dict[str, list[float]] = {name: [] for name, _t in trees}
    expected = (data["messages"][-1][0] if data["messages"] else 0.0) + 0.5
    with tempfile.TemporaryDirectory(prefix="bench-writer-fleet-") as d:
        for i in range(repeat):
            run_dir = Path(d) / f"run{i}"
            run_dir.mkdir()
            results = replay_process(data, [t for _n, t in trees], run_dir)
            paused = results[0]["stream_s"] > expected  # the writers had their messages in bursts
            for (name, _t), r in zip(trees, results):
                cpu[name].append(r["cpu_s"])
                print(f"  {name}: writer CPU {r['cpu_s']:.2f} s over {r['window_s']:.1f} s = {r['cores']:.3f} cores, "
                      f"{r['ms_per_robot_s']:.3f} ms/s a robot; {r['notes']} flush reports; load "
                      f"{os.getloadavg()[0]:.2f}" + ("; paused (both alike)" if paused else ""), flush=True)
            for p in run_dir.iterdir():
                p.unlink()
    for name, _t in trees:
        v = sorted(cpu[name])
        print(f"{name}: writer CPU for the stream median {v[len(v) // 2]:.3f} s, best {v[0]:.3f} s of {len(v)}")
    if base is not None:
        pairs = sorted(t / b for b, t in zip(cpu["base"], cpu["this"]))
        print(f"this / base CPU, per run: {', '.join(f'{p:.3f}' for p in pairs)}; median {pairs[len(pairs) // 2]:.3f}")
    if check:
        if base is None:
            print("--check needs --base")
            return 2
        files, differ = compare_trees(items, base, check_every)
        print(f"same bytes: {files - len(differ)} of {files} files" + (f"; differ: {differ[:5]}" if differ else ""))
        return 1 if differ else 0
    return 0
