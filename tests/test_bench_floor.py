"""The floor benchmark's steps do what they say (clients/bench_floor.py; docs/live-performance.md, "The floor").

Its figures are only worth something if each step does the whole of its job: the samples hold every
message of the stream, the decoder takes all of them, the estimate JSON is one valid ``PoseEstimate``
an update holding that update's pose, and the file holds every record, readable, in each compression.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.reader import make_reader

from clients.bench_floor import (
    FloorResult,
    epoch_jsons,
    estimate_jsons,
    fast_test_data,
    measure,
    records_file,
    update_stamps,
    writer_process_add,
)
from estimators.base import make_estimator
from estimators.runner import run_sequence
from service.messages import PoseEstimate
from service.messages_columnar import decode_batches
from service.session import filter_config_for


@pytest.fixture(scope="module")
def data():
    return fast_test_data(particles=20)


def test_the_samples_hold_every_message_once_and_the_decoder_takes_them(data) -> None:
    assert len(data.raws) == len(data.topics) == len(data.stamps) == data.seq.n_controls + data.seq.n_epochs + len(
        data.seq.truth_stamps_ns)
    k = 0
    for p in data.payloads:
        cb = decode_batches((p,))
        assert cb is not None
        got = cb.c_raw + cb.o_raw + cb.t_raw
        assert 1 <= len(got) <= 64
        assert sorted(got) == sorted(data.raws[k:k + len(got)])  # each sample: the next messages of the stream
        k += len(got)
    assert k == len(data.raws)


def test_update_stamps_are_in_update_order_a_control_first_at_an_epochs_stamp(data) -> None:
    s = update_stamps(data.seq)
    assert len(s) == data.seq.n_controls + data.seq.n_epochs
    assert all(a <= b for a, b in zip(s, s[1:]))
    assert sorted(s) == sorted(np.concatenate((data.seq.control_stamps_ns, data.seq.epoch_stamps_ns)).tolist())


def test_one_valid_estimate_an_update_holding_its_pose(data) -> None:
    cfg, seq = data.cfg, data.seq
    est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
    run = run_sequence(est, seq)
    out = estimate_jsons(data, run.mean_poses, run.epoch_estimates)
    assert len(out) == seq.n_controls + seq.n_epochs
    models = [PoseEstimate.model_validate_json(b) for b in out]
    assert [m.stamp_ns for m in models] == update_stamps(seq)
    assert [m.update_index for m in models] == list(range(1, len(models) + 1))
    controls = [m for m in models if m.trigger == "control"]
    epochs = [m for m in models if m.trigger == "observations"]
    assert len(controls) == seq.n_controls and len(epochs) == seq.n_epochs
    assert [m.observations_processed for m in epochs] == list(range(1, seq.n_epochs + 1))
    # the poses are the offline run's, bit for bit (floats printed as repr)
    assert np.array_equal(np.array([[m.x, m.y, m.theta] for m in controls]), run.mean_poses)
    assert np.array_equal(np.array([[m.x, m.y, m.theta] for m in epochs]), run.epoch_estimates)
    assert [m.trigger_seq for m in controls] == list(range(seq.n_controls))
    only = [PoseEstimate.model_validate_json(b) for b in epoch_jsons(data, run.epoch_estimates)]
    assert np.array_equal(np.array([[m.x, m.y, m.theta] for m in only]), run.epoch_estimates)
    assert [m.stamp_ns for m in only] == seq.epoch_stamps_ns.tolist()


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_file_holds_every_record_in_order(data, compression: str) -> None:
    n = 3000  # several chunks of 256 KiB
    jsons = [b'{"k":%d}' % k for k in range(n // 3)]
    topics = data.topics[:n] + ["/slam/estimate"] * len(jsons)
    stamps = data.stamps[:n] + list(range(len(jsons)))
    payloads = data.raws[:n] + jsons
    with writer_process_add() as bulk:
        blob = records_file(topics, stamps, payloads, compression)
    assert bulk  # the writer process's path was the one taken
    assert records_file(topics, stamps, payloads, compression) == blob  # and it gives the library's bytes
    reader = make_reader(io.BytesIO(blob))
    got = [(ch.topic, m.log_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]
    assert sorted(got) == sorted(zip(topics, stamps, payloads))
    for topic in set(topics):  # each channel's records in the order written
        assert [g for g in got if g[0] == topic] == [r for r in zip(topics, stamps, payloads) if r[0] == topic]
    summary = reader.get_summary()
    assert summary is not None and summary.statistics.message_count == len(payloads)
    assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}


def test_measure_runs_every_step_on_the_whole_stream(data) -> None:
    r = measure(data, repeat=1, compression="none")
    assert isinstance(r, FloorResult)
    assert r.messages == len(data.raws) and r.updates == data.seq.n_controls + data.seq.n_epochs
    assert r.samples == len(data.payloads) and r.records == len(data.raws) + r.updates
    assert min(r.offline_s, r.decode_s, r.estimate_json_s, r.records_s) > 0
    assert r.outside_s == pytest.approx(r.decode_s + r.estimate_json_s + r.records_s)
    assert r.floor_ratio == pytest.approx(1 + r.outside_s / r.offline_s)
    assert r.file_bytes > sum(map(len, data.raws))  # uncompressed: at least every payload


def test_an_unknown_compression_is_refused(data) -> None:
    with pytest.raises(ValueError, match="expected zstd, lz4 or none"):
        measure(data, repeat=1, compression="gzip")


def test_the_comparison_contract_records_each_sample_and_each_epoch(data) -> None:
    r = measure(data, repeat=1, compression="zstd", contract="samples")
    assert r.contract == "samples" and r.records == len(data.payloads) + data.seq.n_epochs
    assert len(data.sample_stamps) == len(data.payloads)
    assert data.sample_stamps == sorted(data.sample_stamps)


def test_an_unknown_contract_is_refused(data) -> None:
    with pytest.raises(ValueError, match="expected one of messages, samples"):
        measure(data, repeat=1, contract="frames")


def test_the_writer_processs_path_is_put_back(data) -> None:
    import mcap.writer as mw

    from service.mcaplog_writer import LogWriter

    before = LogWriter.__dict__["fast_add"], LogWriter.__dict__["fast_add_many"], mw.zstandard
    measure(data, repeat=1, compression="zstd")
    assert (LogWriter.__dict__["fast_add"], LogWriter.__dict__["fast_add_many"], mw.zstandard) == before
