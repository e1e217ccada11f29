"""Bounded buffers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sync.buffer import BoundedQueue, BufferUsageError, PoseBuffer
from sync.interpolate import Refusal, SampleState


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_capacity_is_never_exceeded_and_overflow_is_counted() -> None:
    buf = PoseBuffer(8)
    for k in range(1000):
        assert buf.append(k * 10, _pose(k))
        assert len(buf) <= 8
    assert buf.stats.overflowed == 1000 - 8
    assert list(buf.t_ns) == [k * 10 for k in range(992, 1000)]
    assert buf.T_world_sensor[-1][0, 3] == 999
    assert buf._t.shape == (16,)  # storage fixed at twice the capacity


def test_rejects_out_of_order_and_pose_at() -> None:
    buf = PoseBuffer(4)
    buf.append(100, _pose(0))
    assert not buf.append(100, _pose(1))
    assert not buf.append(50, _pose(1))
    buf.append(200, None, SampleState.INVALID)
    buf.append(300, _pose(2))
    assert buf.stats.rejected == 2
    assert buf.pose_at(100)[1] is Refusal.OK
    assert buf.pose_at(150)[1] is Refusal.SAMPLE_INVALID
    assert buf.pose_at(350)[1] is Refusal.NO_SAMPLE_AFTER
    with pytest.raises(BufferUsageError):
        buf.append(400, None, SampleState.VALID)


def test_evict_keeps_the_lower_bracket() -> None:
    buf = PoseBuffer(16)
    for k in range(10):
        buf.append(k * 10, _pose(k))
    assert buf.evict_before(45) == 4
    assert buf.t_ns[0] == 40
    pose, why = buf.pose_at(45)
    assert why is Refusal.OK and pose[0, 3] == pytest.approx(4.5)
    assert buf.evict_before(0) == 0


@settings(max_examples=50, deadline=None)
@given(ops=st.lists(st.one_of(st.integers(1, 30), st.integers(-30, -1)), max_size=200),
       capacity=st.integers(2, 12))  # fmt: skip
def test_matches_a_reference_list(ops, capacity) -> None:
    """Positive: append that many samples; negative: evict before the newest minus that."""
    buf = PoseBuffer(capacity)
    ref: list[int] = []
    t = 0
    for op in ops:
        if op > 0:
            for _ in range(op):
                t += 7
                buf.append(t, _pose(t))
                ref.append(t)
                ref = ref[-capacity:]
        else:
            cut = t + op * 7
            before = [x for x in ref if x < cut]
            ref = before[-1:] + [x for x in ref if x >= cut]
            buf.evict_before(cut)
        assert list(buf.t_ns) == ref
        assert [p[0, 3] for p in buf.T_world_sensor] == ref


def test_bounded_queue_hands_back_overflow() -> None:
    q: BoundedQueue[int] = BoundedQueue(2)
    assert q.push(1) is None and q.push(2) is None
    assert q.push(3) == 1 and q.overflowed == 1
    assert list(q) == [2, 3] and q.peek() == 2 and q.pop() == 2 and len(q) == 1
