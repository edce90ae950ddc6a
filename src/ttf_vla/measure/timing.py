"""Step times on the device's clock.

CUDA runs kernels asynchronously: a host clock read right after a model call misses the work still queued,
and how much it misses depends on where the call last waited (OpenVLA's decode waits at every token,
OpenVLA-OFT's `off` forward never does). Every step time this package reports is read with `clock`, which
first waits for the device, so the figures of different settings measure the same thing.
"""

from __future__ import annotations

from time import perf_counter

import torch


def synchronize(device: torch.device | str) -> None:
    """Wait until the work queued on `device` has finished; the CPU runs in order, so nothing to wait for there."""
    device = torch.device(device)
    if device.type == "cpu":
        return
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        return
    getattr(torch, device.type).synchronize()  # mps, xpu: the same call; a device without one fails loudly


def clock(device: torch.device | str) -> float:
    """`time.perf_counter()` in seconds, read once `device` has finished the work queued so far."""
    synchronize(device)
    return perf_counter()
