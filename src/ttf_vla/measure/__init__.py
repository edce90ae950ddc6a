"""Measuring a step: counted FLOPs (`flops`, which load cannot move), the device's clock (`timing`, after
queued CUDA work) and tail latency of step times (`latency`: p50 / p90 / p99 / max)."""
