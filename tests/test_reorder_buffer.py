"""The navigator's IMU reorder buffer (services/imu_reorder.ReorderBuffer).

Expected orders follow from the buffer's rule alone: samples are 5 ms apart with consecutive
sequence numbers; a sample overtaken by fewer than REORDER_NS / 5 ms = 4 samples must come out
in time order; a lost sample must not stall the stream longer than REORDER_NS of data time.
"""
import json
import numpy as np
import pytest

from services.imu_reorder import REORDER_NS, ReorderBuffer

P = 5_000_000


def _feed(arrival):
    buf, out, held_max = ReorderBuffer(), [], 0
    for k in arrival:
        out += buf.push(k & 0xFFFF, k * P, k)
        held_max = max(held_max, len(buf))
    return out, buf.flush(), buf.reordered, held_max


def test_in_order_stream_passes_straight_through():
    out, rest, reordered, held = _feed(range(1000))
    assert out == list(range(1000)) and rest == [] and reordered == 0 and held == 0


@pytest.mark.parametrize("seed", range(5))
def test_adjacent_swaps_are_put_back(seed):
    rng = np.random.default_rng(seed)
    arrival = list(range(2000))
    swaps = 0
    k = 0
    while k < len(arrival) - 1:
        if rng.random() < 0.05:
            arrival[k], arrival[k + 1] = arrival[k + 1], arrival[k]
            swaps += 1
            k += 2
        else:
            k += 1
    out, rest, reordered, _ = _feed(arrival)
    assert out + rest == list(range(2000))
    assert reordered == swaps


def test_a_lost_sample_holds_the_stream_at_most_reorder_ns():
    arrival = [k for k in range(100) if k != 50]
    buf, released_at = ReorderBuffer(), {}
    for k in arrival:
        for item in buf.push(k, k * P, k):
            released_at[item] = k
    # sample 51 waits until a sample REORDER_NS newer has arrived, then everything flows again
    assert released_at[51] == 51 + REORDER_NS // P
    assert all(released_at[k] == k for k in range(52 + REORDER_NS // P, 100))
    assert sorted(released_at) == arrival[:len(released_at)]


def test_duplicate_is_released_at_once_for_the_checks_to_reject():
    buf = ReorderBuffer()
    assert buf.push(7, 7 * P, "a") == ["a"]
    assert buf.push(7, 7 * P, "dup") == ["dup"]


def test_sequence_wraps():
    arrival = [65534, 65535, 65537, 65536, 65538]  # seq wraps 65535 -> 0
    buf, out = ReorderBuffer(), []
    for k in arrival:
        out += buf.push(k & 0xFFFF, k * P, k)
    assert out == sorted(arrival)


def test_a_restored_buffer_goes_on_exactly_as_the_original_while_it_waits_for_a_late_sample():
    """A checkpoint taken while sample 2 is missing and 3 is held: both buffers must keep waiting for
    2 (3 is next-but-one after the last released, 1, and only 5 ms old against REORDER_NS), release
    2 and 3 when 2 comes, then carry on; a restore that forgot the last released sample would let 3
    and 4 out before 2 (mutation testing found no test saying so)."""
    def sample(seq):
        return (seq, 5_000_000 * (seq + 1), 0, (0.0,) * 6)
    a = ReorderBuffer()
    out = []
    for seq in (0, 1, 3):
        out += a.push(seq, sample(seq)[1], sample(seq))
    assert [s[0] for s in out] == [0, 1] and len(a) == 1
    b = ReorderBuffer()
    b.restore(json.loads(json.dumps(a.state())))
    for seq, released in ((4, []), (2, [2, 3, 4]), (5, [5])):
        got_a, got_b = a.push(seq, sample(seq)[1], sample(seq)), b.push(seq, sample(seq)[1], sample(seq))
        assert [s[0] for s in got_a] == released and got_b == got_a
    assert [s[0] for s in a.flush()] == [s[0] for s in b.flush()] == []
