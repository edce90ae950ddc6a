import pytest

from ttf_vla.measure.latency import format_tail, tail_latency


def test_nearest_rank_quantiles_are_steps_that_happened():
    values = list(range(1, 101))  # 1 .. 100 ms
    assert tail_latency(values) == {"p50": 50, "p90": 90, "p99": 99, "max": 100}
    spiky = [10.0] * 97 + [50.0, 60.0, 70.0]  # a keyframe-like spike in 3 of 100 steps
    assert tail_latency(spiky) == {"p50": 10.0, "p90": 10.0, "p99": 60.0, "max": 70.0}
    assert tail_latency([7.25]) == {"p50": 7.25, "p90": 7.25, "p99": 7.25, "max": 7.25}
    assert tail_latency([]) is None and format_tail(None) == "no steps"
    assert format_tail(tail_latency([1, 2, 3])) == "2.0 / 3.0 / 3.0 / 3.0 ms (p50 / p90 / p99 / max)"


def test_order_does_not_matter():
    assert tail_latency([3, 1, 2, 9]) == tail_latency([9, 2, 1, 3]) == {"p50": 2, "p90": 9, "p99": 9, "max": 9}
    with pytest.raises((TypeError, ValueError)):
        tail_latency(["fast"])
