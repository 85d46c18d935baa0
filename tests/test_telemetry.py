"""Telemetry: ring seqlock semantics, publisher over real ZeroMQ, drops and gaps, plain payloads."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import numba
import numpy as np
import pytest
import zmq

from hmi.telemetry import TelemetrySubscriber
from rt_core import telemetry as T
from rt_core.effort import EF_F, EF_F_SD, EF_TAU, EF_TAU_SD
from rtd import publisher as PUB
from wire import protocol as P
from wire import state as S


def write(ring, ring_seq, seqs, row=None):
    row = T.new_row() if row is None else row
    for s in seqs:
        row[T.T_T] = s * 1e-3
        row[T.T_Q1] = s
        T.ring_write_k(ring, ring_seq, s, row)


def wait_for(cond, timeout=3.0, step=None):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        if step:
            step()
        time.sleep(0.002)


def drain(sub, timeout_ms=200):
    """Every state sample the subscriber has (until `timeout_ms` of silence), in arrival order."""
    seqs = []
    while (msg := sub.recv(timeout_ms)) is not None:
        seqs.extend(s["seq"] for s in msg.samples)
    return seqs


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.term()


def open_pair(ctx, ring, ring_seq, sub_kwargs=None, **pub_kwargs):
    pub = PUB.TelemetryPublisher(ring, ring_seq, endpoint="tcp://127.0.0.1:*", context=ctx, **pub_kwargs)
    pub.open()
    sub = TelemetrySubscriber(pub.endpoint, (P.TOPIC_STATE,), context=ctx, **(sub_kwargs or {}))
    wait_for(lambda: pub.subscribe_events >= 1, step=lambda: pub.poll_once())
    return pub, sub


# --- layout and ring ----------------------------------------------------------------------------
def test_layout_constants_follow_the_protocol_fields():
    assert T.T_SIZE == S.STATE_WIDTH
    named = {"t": T.T_T, "seq": T.T_SEQ, "mode": T.T_MODE, "q": T.T_Q1, "q_true": T.T_QTRUE1,
             "q_ref": T.T_QREF1, "dq_ref": T.T_DQREF1, "ddq_ref": T.T_DDQREF1, "q_hat": T.T_QHAT1,
             "dq_hat": T.T_DQHAT1, "d_hat": T.T_DHAT1, "tau": T.T_TAU1, "i_ref": T.T_IREF1,
             "i_meas": T.T_IMEAS1, "force": T.T_FX, "x": T.T_X, "x_ref": T.T_XREF, "fault": T.T_FAULT,
             "late_us": T.T_LATE_US, "period_us": T.T_PERIOD_US, "exec_us": T.T_EXEC_US, "slot": T.T_SLOT,
             # the cycle writes the effort estimate as one block in rt_core.effort's EF_* order
             "tau_patient": T.T_TAUP1 + EF_TAU, "tau_patient_sd": T.T_TAUP1 + EF_TAU_SD,
             "f_patient": T.T_TAUP1 + EF_F, "f_patient_sd": T.T_TAUP1 + EF_F_SD,
             # and the therapy law's mode, assistance, resistance and handle error as one block
             "therapy": T.T_THERAPY, "assistance": T.T_THERAPY + 1, "resistance": T.T_THERAPY + 2,
             "handle_error": T.T_THERAPY + 3}
    assert named == S.STATE_OFFSETS and T.T_FP1 == T.T_TAUP1 + EF_F
    assert (T.T_Q2, T.T_FY, T.T_Y, T.T_YREF, T.T_TAU2) == (T.T_Q1 + 1, T.T_FX + 1, T.T_X + 1, T.T_XREF + 1,
                                                          T.T_TAU1 + 1)


def test_rows_become_sample_maps_with_the_protocol_keys_and_types():
    row = np.arange(T.T_SIZE, dtype=float) + 0.5
    row[T.T_SEQ], row[T.T_MODE], row[T.T_FAULT] = 7, S.MODE_RUNNING, math.nan
    (sample,) = T.rows_to_samples(row[None, :])
    assert list(sample) == [f.key for f in S.STATE_FIELDS]
    assert sample["seq"] == 7 and sample["mode"] == S.MODE_RUNNING and sample["fault"] == -1
    assert all(type(sample[k]) is int for k in S.STATE_INT_KEYS)
    assert sample["q"] == [T.T_Q1 + 0.5, T.T_Q2 + 0.5] and sample["t"] == 0.5
    for f in S.STATE_FIELDS:
        assert (len(sample[f.key]) == 2) if f.width == 2 else not isinstance(sample[f.key], list)


def test_reader_returns_every_row_once_in_order():
    ring, ring_seq = T.new_ring(64)
    reader = T.RingReader(ring, ring_seq)
    got = []
    for chunk in (range(0, 10), range(10, 11), range(11, 60)):
        write(ring, ring_seq, chunk)
        rows, lost = reader.read(25)
        while len(rows) or lost:
            assert lost == 0
            got.extend(rows[:, T.T_SEQ].astype(int).tolist())
            assert np.array_equal(rows[:, T.T_Q1], rows[:, T.T_SEQ])
            rows, lost = reader.read(25)
    assert got == list(range(60))


def test_overrun_counts_exactly_the_overwritten_rows():
    ring, ring_seq = T.new_ring(64)
    reader = T.RingReader(ring, ring_seq)
    write(ring, ring_seq, range(200))
    rows, lost = reader.read(1000)
    assert lost == 200 - 64 and reader.lost == 136
    assert rows[:, T.T_SEQ].astype(int).tolist() == list(range(136, 200))


def test_slots_being_written_or_inconsistent_are_lost_not_delivered():
    ring, ring_seq = T.new_ring(16)
    reader = T.RingReader(ring, ring_seq)
    write(ring, ring_seq, range(10))
    ring_seq[3] = -1  # the writer is inside this slot
    ring[5, T.T_SEQ] = 99  # fields of a newer cycle under an old seq
    rows, lost = reader.read(100)
    assert lost == 2 and rows[:, T.T_SEQ].astype(int).tolist() == [0, 1, 2, 4, 6, 7, 8, 9]


class _RacingRing(np.ndarray):
    """A ring view that lets the writer start overwriting a slot while the reader copies rows."""

    race = None

    def __getitem__(self, key):
        if _RacingRing.race is not None and isinstance(key, np.ndarray):
            race, _RacingRing.race = _RacingRing.race, None
            race()
        return np.asarray(self)[key]


def test_slot_overwritten_during_the_copy_is_lost_not_delivered_torn():
    ring, ring_seq = T.new_ring(16)
    write(ring, ring_seq, range(10))
    reader = T.RingReader(ring.view(_RacingRing), ring_seq)

    def writer_enters_slot_4():  # seq 20 lands in slot 4: invalidated, half its fields new
        ring_seq[4] = -1
        ring[4, T.T_SIZE // 2 :] = 20.0  # not T_SEQ: only the second seq check can see it

    _RacingRing.race = writer_enters_slot_4
    rows, lost = reader.read(100)
    assert lost == 1 and rows[:, T.T_SEQ].astype(int).tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 9]


@numba.njit(nogil=True)
def _write_burst(ring, ring_seq, start, n, row):
    """Writer without the GIL, about 4 us per cycle; every field of cycle s holds s, so a torn row
    is detectable."""
    acc = 0.0
    for s in range(start, start + n):
        for k in range(row.shape[0]):
            row[k] = s
        T.ring_write_k(ring, ring_seq, s, row)
        for _ in range(1000):
            acc = acc * 1.0000001 + 1.0
    return acc


def test_concurrent_writer_never_yields_a_torn_row():
    ring, ring_seq = T.new_ring(8)  # tiny ring: the writer laps the reader constantly
    reader = T.RingReader(ring, ring_seq)
    row = T.new_row()
    _write_burst(ring, ring_seq, 0, 1, row)  # compile first
    done = threading.Event()
    total = 50_000

    def writer():
        for start in range(1, total, 1000):
            _write_burst(ring, ring_seq, start, 1000, row)
        done.set()

    w = threading.Thread(target=writer)
    w.start()
    delivered, last = 0, -1.0
    while not done.is_set():
        rows, _ = reader.read(8)
        for r in rows:
            assert np.all(r == r[T.T_SEQ]) and r[T.T_SEQ] > last, "torn or repeated row delivered"
            last = r[T.T_SEQ]
        delivered += len(rows)
    w.join()
    assert delivered > 0 and delivered + reader.lost == reader.next_seq


def test_readers_are_independent_and_a_late_reader_starts_at_the_oldest_row():
    ring, ring_seq = T.new_ring(32)
    write(ring, ring_seq, range(100))
    a, b = T.RingReader(ring, ring_seq), T.RingReader(ring, ring_seq)
    assert a.next_seq == 100 - 32
    assert len(a.read(1000)[0]) == 32 and len(b.read(1000)[0]) == 32 and a.lost == b.lost == 0


# --- publisher + subscriber over ZeroMQ ---------------------------------------------------------
def test_subscriber_that_keeps_up_receives_every_seq_once_in_order(ctx):
    ring, ring_seq = T.new_ring(256)
    pub = PUB.TelemetryPublisher(ring, ring_seq, endpoint="tcp://127.0.0.1:*", context=ctx, interval=0.002)
    pub.start()
    try:
        sub = TelemetrySubscriber(pub.endpoint, context=ctx)
        wait_for(lambda: pub.subscribe_events >= 2)  # both topics
        n = 3000

        def writer():  # about 2 kHz, in bursts, like an RT cycle with a publisher running alongside
            for start in range(0, n, 10):
                write(ring, ring_seq, range(start, start + 10))
                time.sleep(0.005)

        w = threading.Thread(target=writer)
        w.start()
        seqs, statuses = [], 0
        deadline = time.monotonic() + 20
        while len(seqs) < n and time.monotonic() < deadline:
            msg = sub.recv(100)
            if msg and msg.topic == P.TOPIC_STATE:
                assert 1 <= len(msg.samples) <= pub.max_batch
                seqs.extend(s["seq"] for s in msg.samples)
            elif msg:
                statuses += 1
        w.join()
        assert seqs == list(range(n))
        assert sub.tracker.gaps == 0 and sub.tracker.backwards == 0 and sub.tracker.received == n
        assert pub.dropped_samples == 0 and pub.overrun_samples == 0 and pub.samples_sent == n
        assert statuses >= 1
        sub.close()
    finally:
        pub.stop()


@pytest.mark.parametrize("count_drops", [True, False])
def test_stalled_subscriber_costs_the_writer_nothing_and_resumes_with_visible_gaps(ctx, count_drops):
    ring, ring_seq = T.new_ring(4096)
    pub, sub = open_pair(ctx, ring, ring_seq, sub_kwargs={"rcvhwm": 2, "rcvbuf": 8192},
                         sndhwm=2, sndbuf=8192, count_drops=count_drops, max_batch=100)
    try:
        seq, slowest = 0, 0.0
        for _ in range(300):  # the subscriber reads nothing meanwhile
            write(ring, ring_seq, range(seq, seq + 100))
            seq += 100
            t0 = time.perf_counter()
            pub.poll_once()
            slowest = max(slowest, time.perf_counter() - t0)
        assert slowest < 10.0  # not a timing target: a blocking send would hang here forever
        first = drain(sub)
        assert 0 < len(first) < seq
        write(ring, ring_seq, range(seq, seq + 100))
        seq += 100
        pub.poll_once()
        later = drain(sub)
        assert later == list(range(seq - 100, seq))  # fresh data flows again after the stall
        received = first + later
        assert received == sorted(set(received)) and sub.tracker.gaps >= 1 and sub.tracker.missing > 0
        assert pub.overrun_samples == 0
        if count_drops:
            assert pub.dropped_samples > 0
            assert len(received) + pub.dropped_samples == seq  # every cycle delivered or counted
        else:
            assert pub.dropped_samples == 0 and pub.samples_sent == seq
    finally:
        sub.close()
        pub.stop()


def test_publisher_counts_ring_overruns_when_it_falls_behind(ctx):
    ring, ring_seq = T.new_ring(128)
    pub, sub = open_pair(ctx, ring, ring_seq)
    try:
        write(ring, ring_seq, range(1000))
        pub.poll_once()
        assert pub.overrun_samples == 1000 - 128 and pub.stats()["overrun_samples"] == 872
        assert drain(sub) == list(range(872, 1000))
        assert sub.tracker.missing == 0  # this subscriber joined after the lost rows: no gap to see
        write(ring, ring_seq, range(1000, 1300))
        pub.poll_once()
        assert drain(sub) == list(range(1300 - 128, 1300)) and sub.tracker.missing == 300 - 128
    finally:
        sub.close()
        pub.stop()


def _assert_plain(value):
    if isinstance(value, dict):
        assert all(isinstance(k, str) for k in value)
        for v in value.values():
            _assert_plain(v)
    elif isinstance(value, list):
        for v in value:
            _assert_plain(v)
    else:
        assert type(value) in (int, float, str, bool) or value is None, type(value)


def test_payloads_are_plain_msgpack_arrays_of_maps_and_status_maps(ctx):
    ring, ring_seq = T.new_ring(64)
    now = [0.0]
    pub = PUB.TelemetryPublisher(ring, ring_seq, lambda: {"mode": "RUNNING", "mode_code": S.MODE_RUNNING,
                                                        "faults": [], "loop": {"missed": np.int64(3)}},
                               endpoint="tcp://127.0.0.1:*", context=ctx, clock=lambda: now[0])
    pub.open()
    raw = ctx.socket(zmq.SUB)  # plain pyzmq, as PlotJuggler would subscribe
    raw.setsockopt(zmq.LINGER, 0)
    raw.setsockopt(zmq.SUBSCRIBE, b"itbot/")
    raw.connect(pub.endpoint)
    try:
        wait_for(lambda: pub.subscribe_events >= 1, step=lambda: pub.poll_once(now[0]))
        row = T.new_row()
        row[T.T_QTRUE1] = math.nan
        write(ring, ring_seq, range(5), row)
        now[0] = 10.0
        pub.poll_once()
        frames = {}
        while raw.poll(300):
            topic, payload = raw.recv_multipart()
            frames[topic] = payload  # keep the latest of each topic

        def no_ext(code, data):
            raise AssertionError(f"ext type {code} on the wire")

        batch = msgpack.unpackb(frames[b"itbot/state"], raw=False, ext_hook=no_ext)
        assert isinstance(batch, list) and [s["seq"] for s in batch] == list(range(5))
        _assert_plain(batch)
        assert all(isinstance(s["t"], float) for s in batch) and math.isnan(batch[0]["q_true"][0])
        status = msgpack.unpackb(frames[b"itbot/status"], raw=False, ext_hook=no_ext)
        _assert_plain(status)
        assert status["mode"] == "RUNNING" and status["loop"] == {"missed": 3}
        assert status["t"] == 10.0 and status["telemetry"]["samples_sent"] == 5
    finally:
        raw.close()
        pub.stop()


def test_status_is_published_at_the_status_rate_and_survives_a_failing_snapshot(ctx):
    ring, ring_seq = T.new_ring(64)
    calls = []

    def snapshot():
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("daemon bug")
        return {"mode": "IDLE"}

    pub = PUB.TelemetryPublisher(ring, ring_seq, snapshot, endpoint="tcp://127.0.0.1:*", context=ctx)
    pub.open()
    try:
        for k in range(200):  # 2 s of 10 ms polls in virtual time
            pub.poll_once(now=k * 0.01)
        assert 19 <= len(calls) <= 21  # 10 Hz over 2 s
        assert pub.status_errors == 1 and pub.status_sent + pub.status_dropped == len(calls) - 1
        write(ring, ring_seq, range(3))
        assert pub.poll_once(now=2.0) == 3  # state publishing unaffected
    finally:
        pub.stop()


def test_publisher_thread_starts_stops_and_releases_the_endpoint():
    ring, ring_seq = T.new_ring(64)
    pub = PUB.TelemetryPublisher(ring, ring_seq, endpoint="tcp://127.0.0.1:*", interval=0.001)
    pub.start()
    wait_for(lambda: pub.polls >= 5)
    endpoint = pub.endpoint
    pub.stop()  # own context: terminated, so the port is free when stop returns
    again = PUB.TelemetryPublisher(ring, ring_seq, endpoint=endpoint)
    again.open()
    assert again.endpoint == endpoint
    again.stop()


def test_non_loopback_bind_is_refused_without_explicit_opt_in():
    ring, ring_seq = T.new_ring(8)
    with pytest.raises(ValueError, match="not loopback"):
        PUB.TelemetryPublisher(ring, ring_seq, endpoint="tcp://*:5556")
