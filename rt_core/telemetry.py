"""RT -> non-RT telemetry: a preallocated sample ring written by the compiled RT cycle, and its
readers. The daemon's publisher (`rtd.publisher.TelemetryPublisher`) ships it over ZeroMQ without
ever making the RT cycle wait; this module imports neither zmq nor msgpack.

The ring is a float64 array `ring[slots, T_SIZE]` plus an int64 array `ring_seq[slots]` (-1 = empty).
The single writer (the RT cycle, inside its one njit call per tick) fills a preallocated row and
calls `ring_write_k`, which marks the slot invalid, copies the row, then stores the slot's sequence
number last (a seqlock per slot). Readers (`RingReader`: the publisher, a recorder, ...) never write
the ring: each keeps its own cursor, copies the slots it has not seen, and keeps only the rows whose
sequence number was right both before and after the copy. Rows overwritten before they were read
are counted as overruns, so every cycle is either delivered once, in order, or counted as lost.

The row layout comes from `wire.state.STATE_FIELDS` (shared with the subscribers); the `T_*`
constants below are its offsets, for the compiled code that fills rows. The subscriber side is
`hmi.telemetry.TelemetrySubscriber`, which imports no numba.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import types
from numba.extending import intrinsic

from model.jit import njit
from wire.state import STATE_FIELDS, STATE_INT_KEYS, STATE_OFFSETS, STATE_WIDTH

# --- ring row layout (offsets of wire.state.STATE_FIELDS) ----------------------------------
T_T = STATE_OFFSETS["t"]  # s
T_SEQ = STATE_OFFSETS["seq"]  # written by ring_write_k
T_MODE = STATE_OFFSETS["mode"]  # protocol MODE_* code
T_Q1 = STATE_OFFSETS["q"]  # rad, measured
T_Q2 = T_Q1 + 1
T_QTRUE1 = STATE_OFFSETS["q_true"]  # rad, NaN when the plant does not know it
T_QTRUE2 = T_QTRUE1 + 1
T_QREF1 = STATE_OFFSETS["q_ref"]  # rad
T_QREF2 = T_QREF1 + 1
T_DQREF1 = STATE_OFFSETS["dq_ref"]  # rad/s
T_DQREF2 = T_DQREF1 + 1
T_DDQREF1 = STATE_OFFSETS["ddq_ref"]  # rad/s^2
T_DDQREF2 = T_DDQREF1 + 1
T_QHAT1 = STATE_OFFSETS["q_hat"]  # rad
T_QHAT2 = T_QHAT1 + 1
T_DQHAT1 = STATE_OFFSETS["dq_hat"]  # rad/s
T_DQHAT2 = T_DQHAT1 + 1
T_DHAT1 = STATE_OFFSETS["d_hat"]  # rad/s^2
T_DHAT2 = T_DHAT1 + 1
T_TAU1 = STATE_OFFSETS["tau"]  # N m
T_TAU2 = T_TAU1 + 1
T_IREF1 = STATE_OFFSETS["i_ref"]  # A
T_IREF2 = T_IREF1 + 1
T_IMEAS1 = STATE_OFFSETS["i_meas"]  # A, NaN when the plant has no current measurement
T_IMEAS2 = T_IMEAS1 + 1
T_FX = STATE_OFFSETS["force"]  # N, base frame
T_FY = T_FX + 1
T_X = STATE_OFFSETS["x"]  # m, base frame
T_Y = T_X + 1
T_XREF = STATE_OFFSETS["x_ref"]  # m
T_YREF = T_XREF + 1
T_FAULT = STATE_OFFSETS["fault"]  # fault code, 0 = none
T_LATE_US = STATE_OFFSETS["late_us"]
T_PERIOD_US = STATE_OFFSETS["period_us"]
T_EXEC_US = STATE_OFFSETS["exec_us"]
T_SLOT = STATE_OFFSETS["slot"]  # the pacer's grid slot of this cycle (D_SLOT, written by the daemon)
T_TAUP1 = STATE_OFFSETS["tau_patient"]  # N m; then tau_patient_sd, f_patient, f_patient_sd (rt_core.effort)
T_FP1 = STATE_OFFSETS["f_patient"]  # N, base frame
T_THERAPY = STATE_OFFSETS["therapy"]  # rt_core.therapy TH_* code; then assistance, resistance, handle_error
T_SIZE = STATE_WIDTH

DEFAULT_SLOTS = 4096  # about 4 s at 1 kHz: the publisher may stall that long without losing samples


def new_ring(slots: int = DEFAULT_SLOTS) -> tuple[np.ndarray, np.ndarray]:
    """An empty ring: `ring` float64[slots, T_SIZE] and `ring_seq` int64[slots] (all -1)."""
    if slots < 2:
        raise ValueError("a ring needs at least 2 slots")
    return np.zeros((slots, T_SIZE)), np.full(slots, -1, dtype=np.int64)


def new_row() -> np.ndarray:
    """The preallocated row the RT cycle fills before each `ring_write_k` (fields it cannot know,
    such as q_true on hardware, must be set to NaN)."""
    return np.zeros(T_SIZE)


@intrinsic
def _release_fence(typingctx: Any) -> Any:
    """An LLVM release fence: stores before it become visible before stores after it, and the
    compiler may neither reorder them nor drop the slot invalidation as a dead store."""

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        builder.fence("release")
        return context.get_dummy_value()

    return types.void(), codegen


@njit
def ring_write_k(ring: np.ndarray, ring_seq: np.ndarray, seq: int, row: np.ndarray) -> None:
    """Publish `row` as cycle `seq` (>= 0, +1 per call): invalidate the slot, copy the row (with
    T_SEQ set to seq), then commit seq. Never blocks or allocates; a reader seeing the same seq
    before and after copying a slot got a consistent row."""
    slot = seq % ring.shape[0]
    ring_seq[slot] = -1
    _release_fence()
    for k in range(ring.shape[1]):
        ring[slot, k] = row[k]
    ring[slot, T_SEQ] = seq
    _release_fence()
    ring_seq[slot] = seq


class RingReader:
    """One reader's cursor over a ring; several readers may share a ring, each sees every row."""

    def __init__(self, ring: np.ndarray, ring_seq: np.ndarray) -> None:
        self.ring = ring
        self.ring_seq = ring_seq
        self.next_seq = max(0, int(ring_seq.max()) - len(ring_seq) + 1)  # oldest row still held
        self.lost = 0

    def read(self, max_rows: int) -> tuple[np.ndarray, int]:
        """Copy up to `max_rows` new rows in seq order; returns (rows, rows lost in this call), lost
        being rows overwritten by the writer before they could be read."""
        slots = len(self.ring_seq)
        head = int(self.ring_seq.max())  # newest committed seq (the slot being written shows -1)
        if head < self.next_seq:
            return self.ring[:0].copy(), 0
        lost = max(0, head - slots + 1 - self.next_seq)
        start = self.next_seq + lost
        seqs = np.arange(start, min(head + 1, start + max_rows), dtype=np.int64)
        idx = seqs % slots
        before = self.ring_seq[idx]
        rows = self.ring[idx]
        after = self.ring_seq[idx]
        ok = (before == seqs) & (after == seqs) & (rows[:, T_SEQ] == seqs)
        lost += len(seqs) - int(ok.sum())
        self.next_seq = int(seqs[-1]) + 1
        self.lost += lost
        return rows[ok], lost


_SAMPLE_SPEC = tuple((f.key, STATE_OFFSETS[f.key], f.width, f.key in STATE_INT_KEYS) for f in STATE_FIELDS)


def rows_to_samples(rows: np.ndarray) -> list[dict[str, Any]]:
    """Ring rows as "itbot/state" sample maps: floats, ints for seq/mode/fault (-1 if not finite),
    lists of two floats for vectors. Plain Python types only."""
    samples = []
    for r in rows.tolist():
        sample: dict[str, Any] = {}
        for key, off, width, is_int in _SAMPLE_SPEC:
            if width == 1:
                v = r[off]
                sample[key] = (int(v) if math.isfinite(v) else -1) if is_int else v
            else:
                sample[key] = r[off:off + width]
        samples.append(sample)
    return samples
