"""`ttf-vla serve` (the policy server) and `ttf-vla robot` (a LIBERO task driven through a server).

`register(subparsers)` adds both to the `ttf-vla` parser; `python -m ttf_vla.serving.commands` runs them alone.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import sys

from .client import API_KEY_ENV
from ..models.defaults import checkpoint_arg
from ..models.placement import add_placement_args, resolve_placement


def is_loopback(host: str) -> bool:
    """Whether binding `host` keeps the server on this machine (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[] ")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def register(subparsers) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="episode-aware policy server, compatible with OpenVLA's deploy API (needs the 'serve' extra)",
        description="Example: ttf-vla serve --checkpoint DIR --ttf real-robot --host 127.0.0.1 --port 8000. "
        "POST /act, POST /reset, GET /health, GET /sessions/{id}, and openpi's websocket protocol at ws://HOST:PORT/; "
        "see docs/serving.md.",
    )
    serve.add_argument("--checkpoint", default=None, type=checkpoint_arg,
                       help="OpenVLA or OpenVLA-OFT checkpoint directory, or an embedded model's name (libero-object-small, oft-object-small) (default: libero-object-small)")
    serve.add_argument("--ttf", default="real-robot", help="preset, 'off', or preset:key=value,... (default: real-robot, tau 0.01, k 100)")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 exposes it to the network)")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--session-timeout", type=float, default=600.0, help="drop sessions idle this many seconds (default 600)")
    serve.add_argument("--max-body-mb", type=float, default=16.0, help="largest accepted request body or websocket message in MiB (default 16: a full-HD frame)")
    serve.add_argument("--max-sessions", type=int, default=64, help="live sessions; when full, the least recently used idle one is evicted")
    serve.add_argument("--max-instruction-chars", type=int, default=2048, help="longer instructions are refused before tokenising")
    serve.add_argument("--api-key", default=None,
                       help=f"require 'Authorization: Bearer KEY' on every route but /health and /healthz, and on the websocket "
                            f"openpi's 'Authorization: Api-Key KEY' (or Bearer) (default: ${API_KEY_ENV} if set)")
    serve.add_argument("--insecure", action="store_true", help="allow a non-loopback --host without an API key")
    serve.add_argument("--max-batch", type=int, default=8,
                       help="queries of up to this many sessions run as one forward (default 8; 1 = one forward per query)")
    serve.add_argument("--batch-window-ms", type=float, default=5.0,
                       help="how long the first query of a batch waits for others, in ms (default 5)")
    serve.add_argument("--unnorm-key", default=None,
                       help="statistics key of requests that name none (OpenVLA-OFT's clients never send one); "
                            "default: the checkpoint's only key")
    serve.add_argument("--no-center-crop", action="store_true",
                       help="OpenVLA-OFT: skip the server's 0.9-area centre crop (OFT deploy's center_crop=False), "
                            "for robots that send frames already cropped; OpenVLA checkpoints are never cropped")
    add_placement_args(serve)
    serve.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    serve.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    serve.set_defaults(run=_serve)

    robot = subparsers.add_parser(
        "robot",
        help="run a LIBERO task as the robot of a fixed-rate control loop against a policy server",
        description="Example: ttf-vla robot --url http://127.0.0.1:8000 --suite libero_object --task 0 --hz 5. "
        "In process, per setting: ttf-vla robot --checkpoint embedded --ttf off,ttf-kqv:refresh=rolling --task 9 --hz 5",
    )
    robot.add_argument("--url", default="http://127.0.0.1:8000", help="policy server (ttf-vla serve)")
    robot.add_argument("--suite", default="libero_object")
    robot.add_argument("--task", type=int, default=0, help="task index in the suite")
    robot.add_argument("--init-state", type=int, default=0, help="initial state of the first episode")
    robot.add_argument("--episodes", type=int, default=1, help="episodes on consecutive initial states")
    robot.add_argument("--hz", type=float, default=5.0, help="control rate; 0 = as fast as possible (default 5)")
    robot.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's budget)")
    robot.add_argument("--unnorm-key", default=None, help="default: <suite>_no_noops if the server has it")
    robot.add_argument("--session", default=None, help="session id (default: libero-<suite>-<task>)")
    robot.add_argument("--no-center-crop", action="store_true", help="skip the 0.9-area centre crop")
    robot.add_argument("--json", action="store_true", help="one JSON line per tick, then one per episode")
    robot.add_argument("--api-key", default=None, help=f"the server's API key (default: ${API_KEY_ENV} if set)")
    robot.add_argument("--checkpoint", default=None, type=checkpoint_arg,
                       help="run the policy in this process instead of a server: an OpenVLA checkpoint directory, "
                            "or 'libero-object-small' (or 'embedded': the same)")
    robot.add_argument("--ttf", default="off,libero",
                       help="with --checkpoint: comma-separated settings, in turn on each episode (overruns per setting)")
    add_placement_args(robot)
    robot.set_defaults(run=_robot)


def _serve(args) -> int:
    try:
        import fastapi  # noqa: F401
        import msgpack  # noqa: F401
        import uvicorn  # noqa: F401
        import websockets  # noqa: F401  (uvicorn's websocket protocol: without it the websocket route is unreachable)
    except ImportError as error:
        raise RuntimeError(f"the serve command needs the 'serve' extra ({error}): pip install 'ttf-vla[serve]'") from None
    import torch

    from ..settings import parse_setting_list
    from ..policies import inspect_any_checkpoint, load_any_checkpoint, refuse_unnorm_key
    from .server import serve

    settings = parse_setting_list(args.ttf)  # a bad setting fails before the (slow) model load
    if len(settings) != 1:
        raise ValueError(f"serve takes one TTF setting, got {len(settings)}: {[label for label, _ in settings]}")
    ttf = settings[0][0]
    api_key = args.api_key or os.environ.get(API_KEY_ENV) or None
    if api_key is None and not is_loopback(args.host) and not args.insecure:
        raise ValueError(
            f"--host {args.host} exposes the server to the network without authentication: anyone there could drive "
            f"or re-instruct every robot. Give --api-key (or set ${API_KEY_ENV}), or pass --insecure to accept that"
        )
    if args.checkpoint is None:
        from ..models.defaults import DEFAULT_LABEL, default_checkpoint

        print(f"model: {DEFAULT_LABEL}", file=sys.stderr)
        args.checkpoint = str(default_checkpoint())
    refuse_unnorm_key(inspect_any_checkpoint(args.checkpoint), args.unnorm_key, "--unnorm-key")  # before the slow load
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device, dtype = resolve_placement(args.device, args.dtype)
    checkpoint = load_any_checkpoint(args.checkpoint, dtype=dtype, device=device)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    auth = "API key required" if api_key else "no API key"
    print(f"serving {args.checkpoint} with TTF {args.ttf} on http://{args.host}:{args.port} and openpi's websocket "
          f"ws://{args.host}:{args.port}/ ({auth})", file=sys.stderr)
    serve(
        checkpoint,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        ttf=ttf,
        session_timeout_s=args.session_timeout,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        max_sessions=args.max_sessions,
        api_key=api_key,
        max_instruction_chars=args.max_instruction_chars,
        max_batch=args.max_batch,
        batch_window_ms=args.batch_window_ms,
        center_crop=False if args.no_center_crop else None,
        unnorm_key=args.unnorm_key,
    )
    return 0


def _robot(args) -> int:
    from ..envs.tasks import max_steps
    from .robot import LiberoRobot

    if args.max_steps is None:
        args.max_steps = max_steps(args.suite)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(name)s: %(message)s")
    policies, protocol = _robot_policies(args)  # before the env: a bad setting or checkpoint fails first
    wrist = any("wrist" in policy.cameras for _, policy, _ in policies)  # render the wrist camera where one is read
    robot = LiberoRobot(args.suite, args.task, init_state_index=args.init_state,
                        center_crop=False if args.no_center_crop else None, wrist=wrist, protocol=protocol)
    totals = [{"steps": 0, "overruns": 0, "act_ms": []} for _ in policies]  # by position: a label may repeat
    try:
        # Episode by episode, every setting in turn: the settings meet the same machine load, so their
        # overruns compare (one setting's episodes after another's would compare the machine's moods).
        for episode in range(args.episodes):
            for (label, policy, keys), total in zip(policies, totals):
                _drive(robot, label, policy, keys, episode, total, args)
    finally:
        robot.close()
    if len(totals) > 1 and not args.json:
        from ..measure.latency import format_tail, tail_latency

        print(f"\nper setting, {args.episodes} episode(s) each at {args.hz:g} Hz (settings in turn per episode, in this process):")
        for (label, _, _), total in zip(policies, totals):
            print(f"  {label}: {total['overruns']} of {total['steps']} steps overran; "
                  f"policy step {format_tail(tail_latency(total['act_ms']))}")
    return 0


def _robot_policies(args) -> tuple[list[tuple[str, object, list[str] | None]], str]:
    """[(label, policy, unnorm keys)] and the family's LIBERO protocol: the server's one session, or with
    --checkpoint one in-process policy per setting."""
    if args.checkpoint is None:
        from ..policies import family_named
        from .client import PolicyClient

        client = PolicyClient(args.url, session=args.session or f"libero-{args.suite}-{args.task}", api_key=args.api_key)
        health = client.health()
        return [(f"server {args.url}", client, health["unnorm_keys"])], family_named(health["policy"]["family"]).libero
    from ..policies import libero_protocol_of, load_any_checkpoint, policy_for, unnorm_keys_of
    from ..settings import parse_setting_list

    settings = parse_setting_list(args.ttf)  # read once: each policy takes its object
    if args.checkpoint == "embedded":
        from ..models.defaults import default_checkpoint

        args.checkpoint = str(default_checkpoint())
    device, dtype = resolve_placement(args.device, args.dtype)
    checkpoint = load_any_checkpoint(args.checkpoint, dtype=dtype, device=device)
    policies = [(label, policy_for(checkpoint, setting), unnorm_keys_of(checkpoint)) for label, setting in settings]
    return policies, libero_protocol_of(checkpoint)


def _drive(robot, label: str, policy, keys: list[str] | None, episode: int, total: dict, args) -> None:
    """One episode of one policy; adds its steps, overruns and policy step times to `total`."""
    from ..envs.tasks import unnorm_key_for_suite
    from ..measure.latency import format_tail
    from .robot import run_control_loop

    # keys None: the checkpoint carries one set of statistics (its policy refuses a key, with the reason).
    unnorm_key = args.unnorm_key or (None if keys is None else unnorm_key_for_suite(keys, args.suite))

    def print_tick(tick) -> None:
        record = {k: round(v, 3) if isinstance(v, float) else v for k, v in vars(tick).items()}
        print(json.dumps({"setting": label, "tick": record}), flush=True)

    robot.init_state_index = args.init_state + episode
    result = run_control_loop(robot, policy, hz=args.hz or None, max_steps=args.max_steps, unnorm_key=unnorm_key,
                              on_tick=print_tick if args.json else None)
    total["steps"] += result.steps
    total["overruns"] += result.overruns
    total["act_ms"] += [tick.act_ms for tick in result.ticks]
    summary = {"setting": label, "episode": episode, "init_state": robot.init_state_index, **result.summary()}
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(
            f"{label}: episode {episode} (init state {robot.init_state_index}): {'done' if result.done else 'not done'} "
            f"after {result.steps} steps, {result.overruns} overruns; policy step {format_tail(summary['act_tail_ms'])}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ttf-vla", description="ttf-vla serving commands")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, TypeError, RuntimeError, OSError) as error:
        print(f"ttf-vla {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
