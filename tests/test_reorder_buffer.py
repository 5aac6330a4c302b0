"""The navigator's IMU reorder buffer (services/imu_reorder.ReorderBuffer).

Expected orders follow from the buffer's rule alone: samples are 5 ms apart with consecutive
sequence numbers; a sample overtaken by fewer than REORDER_NS / 5 ms = 4 samples must come out
in time order; a lost sample must not stall the stream longer than REORDER_NS of data time.
"""
import json
import numpy as np
import pytest

from protocols.imu_can import SAMPLE_RATE_HZ
from services.navigator.imu_reorder import REORDER_NS, SEQ_MASK, ReorderBuffer, consistent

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
    # a repeat has the newest time tag, not an earlier one: nothing overtook it
    assert buf.reordered == 0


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


def test_the_default_period_is_the_icds_sample_rate():
    """The ICD's 200 Hz (protocols/IMU_CAN_ICD.md) is 5 ms between samples."""
    assert ReorderBuffer().period_ns == round(1e9 / SAMPLE_RATE_HZ) == P


def test_a_time_tag_agrees_with_its_sequence_to_half_a_period_modulo_the_counter_wrap():
    """The rule of :func:`consistent`, worked by hand: sample ``seq`` after ``last_seq`` is due
    ``((seq - last_seq) mod 65536)`` periods later, to within half a period either way (the bound
    itself included), and a counter that came round is 65536 periods (327.68 s at 5 ms) on."""
    half = P // 2
    assert consistent(1, P, 0, 0, P)
    assert consistent(1, P + half, 0, 0, P) and consistent(1, P - half, 0, 0, P)  # the bound itself
    assert not consistent(1, P + half + 1, 0, 0, P) and not consistent(1, P - half - 1, 0, 0, P)
    assert consistent(1, P - 1, 0, 0, P)  # a tag a nanosecond early is due, not 65536 periods late
    wrap = (SEQ_MASK + 1) * P
    assert consistent(5, wrap, 5, 0, P) and consistent(6, wrap + P, 5, 0, P)  # one whole wrap on
    assert consistent(5, 7 * wrap - half, 5, 0, P)
    for periods in (65534, 65535, 65537, 65538):  # near a wrap, but not one: the counter says otherwise
        assert not consistent(5, periods * P, 5, 0, P)
    assert consistent(4, 4 * P, 5, 5 * P, P)  # a late (older) sample agrees too
    # with an odd period the bound is the whole nanoseconds within half of it
    assert consistent(1, 7 + 3, 0, 0, 7) and not consistent(1, 7 + 4, 0, 0, 7)


def test_a_sample_arriving_reorder_ns_behind_the_newest_is_released_at_once():
    """0, then 5 (1 to 4 missing: held), then 9: 9 is REORDER_NS (4 periods) newer than 5, so 5 is
    released and 9 held (6 to 8 missing).  Then 4 arrives: 5 periods behind the newest seen (9),
    more than REORDER_NS, so it is released at once for the order check to reject; arriving last
    does not make it the newest."""
    buf = ReorderBuffer()
    assert buf.push(0, 0, 0) == [0]
    assert buf.push(5, 5 * P, 5) == []
    assert buf.push(9, 9 * P, 9) == [5]
    assert buf.push(4, 4 * P, 4) == [4]
    assert buf.reordered == 1 and len(buf) == 1
    # 10 is only one period newer than the held 9, which is not next after 4: 9 waits for 13
    assert buf.push(10, 10 * P, 10) == []
    assert buf.push(13, 13 * P, 13) == [9, 10]
