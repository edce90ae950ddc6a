"""Every reported step time is read on the device's clock: after the device finished the step's work.

No GPU here, so a test double stands in for the device: it records when the timing waited for the device,
when the clock was read and when the model ran, and the clock answers fixed times.
"""

import urllib.request

import numpy as np
import pytest
import torch

from ttf_vla.measure import timing
from ttf_vla.models.oft import random_oft_checkpoint
from ttf_vla.policies import OFTPolicy, act_chunk_batch
from ttf_vla.policies import OpenVLAPolicy, act_batch

KEY = "libero_object_no_noops"
TICK_S = 0.25  # the fake clock advances this much per reading: every step reports 250 ms


@pytest.fixture
def events(monkeypatch):
    """The order of device waits, clock readings and model calls."""
    log = []
    now = iter(np.arange(1, 1000) * TICK_S)
    monkeypatch.setattr(timing, "synchronize", lambda device: log.append(("sync", torch.device(device).type)))
    monkeypatch.setattr(timing, "perf_counter", lambda: log.append("clock") or float(next(now)))
    return log


def spy(monkeypatch, owner, name, log, label="model"):
    real = getattr(owner, name)

    def call(*args, **kwargs):
        out = real(*args, **kwargs)
        log.append(label)  # the call has returned: what the clock must wait behind
        return out

    monkeypatch.setattr(owner, name, call)


def assert_timed_on_the_device(log, ms: float):
    """The step opened and closed with a device wait followed by a clock reading, every model call between."""
    assert log[:2] == [("sync", "cpu"), "clock"] and log[-2:] == [("sync", "cpu"), "clock"], log
    assert "model" in log[2:-2] and log.count("clock") == 2, log
    assert ms == pytest.approx(TICK_S * 1000.0)  # the step's time is exactly those two readings apart


def test_synchronize_waits_for_a_cuda_device_and_not_for_the_cpu(monkeypatch):
    waited = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: waited.append(device))
    timing.synchronize("cpu")
    assert waited == []
    timing.synchronize(torch.device("cuda", 1))
    timing.synchronize("cuda:0")
    assert waited == [torch.device("cuda", 1), torch.device("cuda", 0)]  # the model's device, not the current one


def test_clock_reads_after_the_wait(monkeypatch):
    log = []
    monkeypatch.setattr(timing, "synchronize", lambda device: log.append("sync"))
    monkeypatch.setattr(timing, "perf_counter", lambda: log.append("clock") or 7.0)
    assert timing.clock("cuda:0") == 7.0 and log == ["sync", "clock"]


@pytest.mark.parametrize("setting", ["off", "libero"])
def test_openvla_act_times_on_the_device(tiny_checkpoint, moving_frames, monkeypatch, events, setting):
    policy = OpenVLAPolicy(tiny_checkpoint, setting=setting)
    spy(monkeypatch, tiny_checkpoint.model, "step_batch", events)
    policy.act(moving_frames[0], "pick up the ketchup", KEY)
    assert_timed_on_the_device(events, policy.last.ms)


def test_the_reuse_path_times_on_the_device(tiny_checkpoint, moving_frames, monkeypatch, events):
    import ttf_vla.policies.openvla as policy_module

    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv")
    spy(monkeypatch, policy_module, "reuse_step", events)
    policy.act(moving_frames[0], "pick up the ketchup", KEY)
    assert_timed_on_the_device(events, policy.last.ms)


def test_openvla_act_batch_times_on_the_device(tiny_checkpoint, moving_frames, monkeypatch, events):
    policies = [OpenVLAPolicy(tiny_checkpoint, setting="libero") for _ in range(2)]
    spy(monkeypatch, tiny_checkpoint.model, "step_batch", events)
    act_batch(policies, list(moving_frames[:2]), ["pick up the ketchup", "open the drawer"], [KEY, KEY])
    assert_timed_on_the_device(events, policies[0].last.ms)
    assert policies[1].last.ms == policies[0].last.ms  # the batch's time


@pytest.fixture(scope="module")
def oft_checkpoint():
    return random_oft_checkpoint("tiny", seed=0)


@pytest.mark.parametrize("setting", ["off", "libero"])
def test_oft_act_chunk_times_on_the_device(oft_checkpoint, moving_frames, monkeypatch, events, setting):
    # OFT's `off` forward has no sync of its own: this is the path whose time a GPU would cut short.
    policy = OFTPolicy(oft_checkpoint, setting=setting)
    spy(monkeypatch, oft_checkpoint.model, "step_batch", events)
    policy.act_chunk(moving_frames[0], moving_frames[1], np.zeros(8), "pick up the milk", KEY)
    assert_timed_on_the_device(events, policy.last.ms)


def test_oft_act_chunk_batch_times_on_the_device(oft_checkpoint, moving_frames, monkeypatch, events):
    policies = [OFTPolicy(oft_checkpoint, setting="off") for _ in range(2)]
    spy(monkeypatch, oft_checkpoint.model, "step_batch", events)
    act_chunk_batch(policies, list(moving_frames[:2]), list(moving_frames[2:4]), [np.zeros(8)] * 2,
                    ["pick up the milk"] * 2, [KEY, KEY])
    assert_timed_on_the_device(events, policies[0].last.ms)


def test_the_servers_step_time_header_is_the_device_timed_one(oft_checkpoint, moving_frames, monkeypatch, events):
    pytest.importorskip("fastapi")
    from ttf_vla.serving import jsonnumpy
    from ttf_vla.serving.server import create_app, serve_in_thread

    app = create_app(oft_checkpoint, "off")
    spy(monkeypatch, oft_checkpoint.model, "step_batch", events)
    payload = {"image": moving_frames[0], "wrist_image": moving_frames[1], "state": np.zeros(8), "instruction": "go",
               "unnorm_key": KEY}
    with serve_in_thread(app) as url:
        request = urllib.request.Request(url + "/act", data=jsonnumpy.dumps(payload).encode(), method="POST")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(request, timeout=30) as response:
            ms = float(response.headers["X-TTF-Ms"])
    assert_timed_on_the_device(events, ms)
