import threading

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from ttf_vla.measure import flops


def test_meter_counts_only_in_its_context_and_by_phase():
    meter = flops.Meter()
    flops.add(10)  # no active meter: nothing happens
    with flops.metering(meter):
        flops.add(5)
        with flops.phase("prefill"):
            flops.add(7)
            flops.add(3, phase="probe")
        flops.add(1)
    flops.add(100)
    assert meter.flops == {"other": 6, "prefill": 7, "probe": 3} and meter.total == 16
    assert set(meter.ms) == {"prefill"} and meter.ms["prefill"] >= 0
    with flops.phase("decode"):  # no meter: a no-op context
        pass


def test_meters_in_two_threads_do_not_mix():
    results = {}

    def work(name, amount):
        meter = flops.Meter()
        with flops.metering(meter):
            for _ in range(1000):
                flops.add(amount)
        results[name] = meter.total

    threads = [threading.Thread(target=work, args=(n, a)) for n, a in (("a", 1), ("b", 2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == {"a": 1000, "b": 2000}


def test_hooks_match_torch_flop_counter_on_linear_and_conv():
    model = nn.Sequential(nn.Conv2d(3, 8, 4, stride=4), nn.Flatten(2), nn.Linear(16, 5), nn.Linear(5, 7, bias=False))
    flops.install_hooks(model)
    flops.install_hooks(model)  # idempotent: still one hook per module
    x = torch.randn(2, 3, 16, 16)
    meter = flops.Meter()
    with torch.no_grad(), flops.metering(meter), FlopCounterMode(display=False) as reference:
        model(x)
    assert meter.total == reference.get_total_flops() > 0


def test_formulas():
    assert flops.attention_flops(1, 2, 3, 4, 5) == 2 * (2 * 1 * 2 * 3 * 4 * 5)
    assert flops.linear_flops(3, torch.zeros(4, 5)) == 2 * 3 * 20
