"""Serving TTF to robots: an episode-aware HTTP policy server (OpenVLA's deploy API), the robot loop.

`jsonnumpy` and `robot` need only numpy; `server` needs the `serve` extra (FastAPI + uvicorn) and is
imported on first use of `create_app` / `serve_in_thread`.
"""

from .jsonnumpy import JsonNumpyError, decode_array, encode_array
from .robot import LiberoRobot, LoopResult, Robot, Tick, run_control_loop

__all__ = [
    "JsonNumpyError",
    "LiberoRobot",
    "LoopResult",
    "Robot",
    "Tick",
    "create_app",
    "decode_array",
    "encode_array",
    "run_control_loop",
    "serve_in_thread",
]


def __getattr__(name: str):
    if name in ("create_app", "serve_in_thread"):
        from . import server

        return getattr(server, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
