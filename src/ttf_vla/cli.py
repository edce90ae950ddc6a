"""The `ttf-vla` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .models.defaults import DEFAULT_TASKS, checkpoint_arg, checkpoint_or_default
from .models.placement import add_placement_args, resolve_placement


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, TypeError, RuntimeError) as error:
        print(f"ttf-vla {args.command}: error: {error}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    from .policies.registry import FAMILIES

    parser = argparse.ArgumentParser(prog="ttf-vla", description="Temporal Token Fusion for VLA policies.")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="baseline vs TTF with the embedded model: a moving-object scene, then a real LIBERO episode pair")
    demo.add_argument("--out", default="out/demo", help="folder for the mask picture, the episode lines and the videos")
    demo.add_argument("--frames", type=int, default=12)
    demo.add_argument("--passes", type=int, default=3, help="interleaved passes over the frames; a step's time is its least (default 3)")
    demo.add_argument("--ttf", default="libero", help="TTF setting to compare against the baseline")
    demo.add_argument("--libero-steps", type=int, default=None, help="cap on the policy steps of the LIBERO episode pair (default: the suite's 280; 0 skips it)")
    demo.set_defaults(run=_demo)

    tiny = commands.add_parser("make-tiny-checkpoint", help="write a small random OpenVLA (or OpenVLA-OFT, or pi0) in the real checkpoint layout")
    tiny.add_argument("dir")
    tiny.add_argument("--size", default="tiny", choices=["tiny", "mid"])
    tiny.add_argument("--arch", default="openvla", choices=[family.name for family in FAMILIES],
                      help="oft: OpenVLA-OFT's layout, the VLA plus action_head--0_checkpoint.pt and proprio_projector--0_checkpoint.pt; "
                      "pi0: LeRobot's layout (config.json, model.safetensors, the processor files with the statistics)")
    tiny.add_argument("--seed", type=int, default=0)
    tiny.set_defaults(run=_make_tiny)

    act = commands.add_parser("act", help="run a frame sequence through the policy, one line per frame")
    act.add_argument("--checkpoint", default=None, type=checkpoint_arg,
                     help="OpenVLA, OpenVLA-OFT or pi0 checkpoint directory, or an embedded model's name (libero-object-small, oft-object-small) "
                     "(default: libero-object-small)")
    act.add_argument("--frames", required=True, help="a folder of PNG/JPEG frames (sorted by name) or a [T,H,W,3] uint8 .npy")
    act.add_argument("--wrist-frames", default=None, help="OpenVLA-OFT, pi0: the wrist camera's frames, as --frames (one per frame)")
    act.add_argument("--proprio", default=None, help="OpenVLA-OFT, pi0: a [T, 8] .npy of raw proprio (eef position, axis-angle, finger joints)")
    act.add_argument("--instruction", required=True)
    act.add_argument("--unnorm-key", default=None, help="action statistics key (needed when the checkpoint has several; "
                     "pi0 carries one set and takes none)")
    act.add_argument("--ttf", default="libero", help="'off', a TTF preset, vla-cache, vla-cache+ttf or ttf-kqv, each with :key=value,... "
                     "(e.g. libero:keyframe=5, ttf-kqv:towers=1; OpenVLA-OFT and pi0: off and the presets)")
    act.add_argument("--json", action="store_true", help="print one JSON object per frame and nothing else on stdout")
    add_placement_args(act)
    act.set_defaults(run=_act)

    evaluate = commands.add_parser("eval", help="closed-loop evaluation").add_subparsers(dest="benchmark", required=True)
    libero = evaluate.add_parser(
        "libero",
        help="LIBERO as the checkpoint's family evaluates it (OpenVLA's and OFT's protocol, or openpi's for pi0); "
        "several TTF settings on the same (paired) episodes",
        description="Example: ttf-vla eval libero --checkpoint DIR --suite libero_object --ttf off,libero "
        "--trials 20 --tasks 0-9 --workers 2 --out runs/object. Keyframe sweep: --ttf off,libero:K=2,libero,libero:K=5,libero:K=10.",
    )
    libero.add_argument("--checkpoint", default=None, type=checkpoint_arg,
                        help="OpenVLA, OpenVLA-OFT or pi0 checkpoint directory, or an embedded model's name (libero-object-small, oft-object-small) (default: libero-object-small, on its tasks)")
    libero.add_argument("--suite", default="libero_object", help="one or more suites, comma-separated (libero_spatial, libero_object, libero_goal, libero_10, or a LIBERO-PRO variant)")
    libero.add_argument("--ttf", default="off,libero", help="comma-separated settings: off, presets, vla-cache, vla-cache+ttf, ttf-kqv, each with :key=value (default: off,libero)")
    libero.add_argument("--trials", type=int, default=20, help="initial states per task: the first N (paper: 20, OpenVLA: 50)")
    libero.add_argument("--first-init", type=int, default=0, help="start the trials at this initial state (N .. N + trials - 1), "
                        "e.g. to replicate a finding on states a run has not seen (default: 0)")
    libero.add_argument("--tasks", default=None, help="task indices: 0-9, 0,3,5, or all (default: all; with the embedded model, the tasks it was trained on: "
        + ",".join(map(str, DEFAULT_TASKS)) + ")")
    libero.add_argument("--workers", type=int, default=1, help="worker processes (local) or Ray actors (ray), each with its own env and model")
    libero.add_argument("--envs", type=int, default=0, help="N simulator processes feeding one batched model in this process "
                        "(one copy of the model instead of one per worker; default 0: off)")
    libero.add_argument("--executor", choices=("local", "ray"), default="local", help="local: worker processes on this machine; ray: Ray actors on a cluster (pip install 'ttf-vla[ray]', docs/ray.md)")
    libero.add_argument("--ray-address", default=None, help="with --executor ray: HOST:PORT or auto to join a running cluster (default: a local Ray instance for the run)")
    libero.add_argument("--gpus-per-worker", type=float, default=0.0, help="with --executor ray: GPUs per actor (1 for the 7B model; a fraction shares a GPU)")
    libero.add_argument("--cpus-per-worker", type=float, default=1.0, help="with --executor ray: CPUs per actor (its torch threads)")
    libero.add_argument("--out", required=True, help="results folder; rerunning with the same --out resumes")
    libero.add_argument("--max-steps", type=int, default=None, help="cap the policy steps per episode (quick runs)")
    libero.add_argument("--no-center-crop", action="store_true", help="skip the 0.9-area centre crop of OpenVLA's protocol (use for "
                        "checkpoints not trained with it; openpi's protocol, pi0's, has none)")
    libero.add_argument("--seed", type=int, default=7)
    libero.add_argument("--video", action="store_true", help="save each episode as a GIF with the recompute mask drawn over it")
    libero.add_argument("--allow-errors", action="store_true", help="exit 0 even when episodes raised")
    libero.add_argument("--allow-sim-drift", action="store_true",
                        help="run on a simulator stack that is not the benchmark's (MuJoCo 3.3.2); the report marks every table with it")
    libero.add_argument("--perturb", default=None, metavar="SPEC[,SPEC...]",
                        help="perturbed arms beside the unperturbed one, every setting paired on the same perturbed frames: "
                        "noise:std=S, flicker:amp=A, occlude:size=P,p=Q,frames=F, stall:p=Q, jitter:px=N, jpeg:q=Q (the camera frame); "
                        "light:scale=X, camera:dx=..,dy=..,dz=.., texture:srgb=P,gain=G,marked=M (the scene, at reset; "
                        "texture:marked=1 renders as MuJoCo >= 3.3.3 does). docs/robustness.md, docs/simulator.md")
    libero.add_argument("--perturb-only", action="store_true", help="run the --perturb arms alone, without the unperturbed one")
    libero.add_argument("--dry-run", action="store_true",
                        help="check the command and print what it would run: the planned episodes, those --out already holds per arm, "
                        "and a rough time left (nothing runs, nothing is written)")
    add_placement_args(libero)
    libero.set_defaults(run=_eval_libero)

    report = commands.add_parser("report", help="tables (paper Table 1/4 shape), paired statistics and plots of an eval folder")
    report.add_argument("dir")
    report.add_argument("--baseline", default="off", help="the setting the others are compared with")
    report.set_defaults(run=_report)

    doctor = commands.add_parser("doctor", help="the direct dependencies against the lock CI tested, and is the simulator stack "
                                 "the LIBERO benchmark's? (exit 1 if not)")
    doctor.add_argument("--simulate", action="store_true",
                        help="also render and simulate the reference scenes and compare them with the stored reference (one to two minutes)")
    doctor.add_argument("--all-packages", action="store_true",
                        help="also list every installed package whose version is not the lock's (`make check-latest` prints these)")
    doctor.add_argument("--strict", action="store_true", help="exit 1 also when a direct dependency's version is not the lock's")
    doctor.set_defaults(run=_doctor)

    from .serving.commands import register as register_serving

    register_serving(commands)

    from .demos.commands import register as register_demos

    register_demos(commands)

    from .training.commands import register as register_training

    register_training(commands)
    return parser


def _demo(args) -> int:
    from .models.defaults import DEFAULT_LABEL
    from .quickstart import format_table, run_demo

    print(f"model: {DEFAULT_LABEL}\n")
    result = run_demo(args.out, num_frames=args.frames, ttf=args.ttf, passes=args.passes)
    print("Generated moving-object frames (not a LIBERO scene: this part shows the mechanics, not the task):\n")
    print(format_table(result))
    print(f"\nmask picture: {result.picture}  (dimmed = reused, red = pixels changed, blue = attention top-k, magenta = both)")
    if args.libero_steps is not None and args.libero_steps <= 0:
        return 0
    try:
        import ttf_vla.envs.libero  # noqa: F401  (sets headless rendering)
        import libero  # noqa: F401
    except ImportError:
        print("\nLIBERO is not installed: skipping the closed-loop part (pip install 'ttf-vla[libero]')", file=sys.stderr)
        return 0
    from .models.defaults import DEMO_INIT, DEMO_TASK
    from .quickstart import run_libero_demo

    out = Path(args.out) / "libero"
    budget = f"up to {args.libero_steps}" if args.libero_steps else "up to 280"
    print(f"\nA real LIBERO closed loop: libero_object task {DEMO_TASK}, initial state {DEMO_INIT}, {budget} policy steps, baseline and {args.ttf}:\n")
    store = run_libero_demo(out, max_steps=args.libero_steps, ttf=args.ttf)
    _print_report(str(out))
    print("\nThe two episodes ran one after the other in this process. GFLOPs/step is counted, so load does not move it; "
          "policy ms/step is one pass over episodes that each follow their own trajectory, and on a shared CPU it moves "
          "with whatever else runs: a rough figure (benchmarks/step_time.py measures the ratio).")
    videos = [line["video"] for line in store.lines if line.get("video")]
    print(f"\nepisode videos with the recompute mask: {', '.join(videos)}")
    return 0


def _doctor(args) -> int:
    from .envs.simulator import BENCHMARK_STACK, WHY, FIX, simulator_stack, stack_drift

    versions_differ = _doctor_versions(args.all_packages)
    stack = simulator_stack()
    print(f"{'simulator':31s} {'installed':14s} {'benchmark':14s}")
    for name, expected in BENCHMARK_STACK.items():
        found = stack[name]
        print(f"{name:31s} {found or 'not installed':14s} {expected:14s} {'ok' if found == expected else 'DIFFERS'}")
    print(f"{'MUJOCO_GL':31s} {stack['MUJOCO_GL'] or '(unset)'}")
    drift = stack_drift(stack)
    if drift:
        print(f"\nThis is not the LIBERO benchmark's simulator stack. {WHY}.\nTo fix it, {FIX}.")
    else:
        print("\nThis is the LIBERO benchmark's simulator stack.")
    if args.simulate:
        from .envs.fidelity import compare, measure

        print("\nrendering and simulating the reference scenes...", file=sys.stderr, flush=True)
        problems = compare(measure())
        for problem in problems:
            print(f"- {problem}")
        print("The reference scenes differ from the benchmark's." if problems else
              "The reference scenes match the benchmark's: reset frames, the bowl's seating and the open-loop sequence.")
        drift = drift or problems
    return 1 if drift or (args.strict and versions_differ) else 0


def _doctor_versions(all_packages: bool) -> bool:
    """Print each direct dependency's installed version beside the lock's; whether any differs."""
    from .locks import DEMO_LOCK, DEV_LOCK, direct_rows, drifted_packages

    rows = direct_rows()
    print(f"{'dependency':31s} {'installed':14s} {'lock':14s}")
    for row in rows:
        name = row.name if row.extra is None else f"{row.name} [{row.extra}]"
        if row.installed is None:
            verdict = "not installed" + (f" (the {row.extra} extra{'s' if ',' in row.extra else ''})" if row.extra else ": REQUIRED")
        else:
            verdict = "DIFFERS from the lock" if row.differs else "ok"
        print(f"{name:31s} {row.installed or '-':14s} {row.locked or '(not locked)':14s} {verdict}")
    missing = [row.name for row in rows if row.installed is None and row.extra is None]
    differ = [row.name for row in rows if row.differs]
    if differ or missing:
        print(f"\n{', '.join(differ + missing)}: not the versions CI tested ({DEV_LOCK.parent}). From a clone, `make demo` "
              f"and `make test` install those; elsewhere: pip install --require-hashes -r {DEMO_LOCK} (or {DEV_LOCK.name}).")
    else:
        print("\nEvery installed direct dependency is at the version CI tested.")
    if all_packages:
        drifted = drifted_packages()
        print(f"\n{len(drifted)} installed package(s) not at the lock's version{':' if drifted else '.'}")
        for row in drifted:
            print(f"  {row.name:30s} {row.installed:14s} lock {row.locked or '(not in the lock)'}")
    print()
    return bool(differ or missing)


def _eval_libero(args) -> int:
    from .evaluation.libero_eval import EvalConfig, dry_run, evaluate, parse_tasks

    checkpoint, tasks = args.checkpoint, parse_tasks(args.tasks)
    if checkpoint is None:
        checkpoint = checkpoint_or_default(None)
        if args.tasks is None:
            tasks = list(DEFAULT_TASKS)
    device, dtype = resolve_placement(args.device, args.dtype)
    config = EvalConfig(
        checkpoint=checkpoint,
        suites=[s.strip() for s in args.suite.split(",") if s.strip()],
        settings=[args.ttf],
        out=args.out,
        trials=args.trials,
        first_init=args.first_init,
        tasks=tasks,
        workers=args.workers,
        max_steps=args.max_steps,
        center_crop=False if args.no_center_crop else None,  # None: the checkpoint's LIBERO protocol decides
        seed=args.seed,
        dtype="bf16" if str(dtype).endswith("bfloat16") else "fp32",
        device=str(device),
        video=args.video,
        allow_errors=args.allow_errors,
        allow_sim_drift=args.allow_sim_drift,
        perturb=[args.perturb] if args.perturb else [],
        perturb_only=args.perturb_only,
    )
    executor = None
    if args.envs:
        if args.executor == "ray" or args.workers != 1:
            raise ValueError("--envs runs its simulators beside one model on this machine: leave out --workers and --executor ray "
                             "(on a cluster, --executor ray with a GPU per actor)")
        from .evaluation.vector import VectorExecutor

        executor = VectorExecutor(args.envs)
    if args.executor == "ray":
        from .evaluation.ray_executor import RayExecutor

        executor = RayExecutor(address=args.ray_address, cpus_per_worker=args.cpus_per_worker, gpus_per_worker=args.gpus_per_worker)
    elif args.ray_address or args.gpus_per_worker or args.cpus_per_worker != 1.0:
        raise ValueError("--ray-address, --gpus-per-worker and --cpus-per-worker need --executor ray")
    if args.dry_run:
        print(dry_run(config, parallel=args.envs or None))
        return 0
    store = evaluate(config, executor=executor)
    errors = [line for line in store.lines if line.get("error")]
    _print_report(args.out)
    if errors:
        print(f"{len(errors)} episode(s) raised errors (tracebacks in {Path(args.out) / 'eval.log'})", file=sys.stderr)
        return 0 if args.allow_errors else 1
    return 0


def _report(args) -> int:
    if not (Path(args.dir) / "episodes.jsonl").is_file():
        raise FileNotFoundError(f"{args.dir} has no episodes.jsonl (is it a `ttf-vla eval` --out folder?)")
    _print_report(args.dir, args.baseline)
    return 0


def _print_report(out_dir: str, baseline: str = "off") -> None:
    from .reporting.markdown import format_markdown
    from .reporting.report import write_report

    report = write_report(out_dir, baseline=baseline)
    print(format_markdown(report))
    written = ", ".join(p for p in report["paths"].values() if p)
    print(f"\nwritten: {written}", file=sys.stderr)


def _make_tiny(args) -> int:
    from .policies import family_named

    family = family_named(args.arch)
    path = family.make_tiny(args.dir, size=args.size, seed=args.seed)
    print(f"wrote a {args.size} random {family.title} checkpoint to {path}")
    return 0


def _print_queries(records, as_json: bool, line, unit: str, units: str) -> None:
    """Each query's record as one JSON line (or as `line(record)`), then the policy's tail latency over them."""
    from .measure.latency import format_tail, tail_latency

    ms = []
    for record in records:
        ms.append(record["ms"])
        print(json.dumps(record) if as_json else line(record), flush=True)
    if not as_json:
        print(f"policy {unit} {format_tail(tail_latency(ms))} over {len(ms)} {units}")


def load_proprio(path: str | Path) -> np.ndarray:
    """A [T, 8] .npy of raw proprio, finite."""
    path = Path(path)
    if path.suffix != ".npy" or not path.is_file():
        raise FileNotFoundError(f"--proprio {path}: expected a [T, 8] .npy file")
    proprio = np.load(path)
    if proprio.ndim != 2 or proprio.shape[1] != 8 or not np.issubdtype(proprio.dtype, np.floating):
        raise ValueError(f"--proprio must be a [T, 8] float array (eef position, axis-angle, finger joints), "
                         f"got shape {proprio.shape} dtype {proprio.dtype}")
    return proprio


def load_frames(path: str | Path) -> np.ndarray:
    """A folder of images (sorted by name) or a .npy array -> [T, H, W, 3] uint8."""
    from PIL import Image

    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not files:
            raise ValueError(f"{path} holds no .png/.jpg frames")
        frames = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])
    elif path.suffix == ".npy" and path.is_file():
        frames = np.load(path)
    else:
        raise FileNotFoundError(f"--frames {path}: expected a folder of PNG/JPEG frames or a .npy file")
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be [T, H, W, 3] uint8, got shape {frames.shape} dtype {frames.dtype}")
    return frames


def _act(args) -> int:
    """One query per frame through the policy the checkpoint's family runs: a line (or a JSON object) per query."""
    from .policies import Observation, family_of, policy_for, refuse_unnorm_key
    from .settings import parse_setting_list

    args.checkpoint = checkpoint_or_default(args.checkpoint)
    family = family_of(args.checkpoint)
    settings = parse_setting_list(args.ttf)  # a bad setting fails before the (slow) model load
    if len(settings) != 1:
        raise ValueError(f"act takes one setting, got {len(settings)}: {[label for label, _ in settings]}")
    config = family.inspect(args.checkpoint)  # checked before the (slow) model load
    cameras, proprio_dim = family.inputs(config)
    refuse_unnorm_key(config, args.unnorm_key, "--unnorm-key")
    frames = {"primary": load_frames(args.frames)}
    reads_wrist, reads_proprio = "wrist" in cameras, bool(proprio_dim)
    if (args.wrist_frames or args.proprio) and not (reads_wrist or reads_proprio):
        raise ValueError(f"--wrist-frames and --proprio are OpenVLA-OFT and pi0 inputs; {args.checkpoint} is an {family.title} checkpoint")
    if (reads_wrist and not args.wrist_frames) or (reads_proprio and not args.proprio):
        raise ValueError(f"{args.checkpoint} is an {family.title} checkpoint: pass --wrist-frames and --proprio beside --frames")
    if reads_wrist:
        frames["wrist"] = load_frames(args.wrist_frames)
    proprio = load_proprio(args.proprio) if reads_proprio else None
    counts = {len(f) for f in frames.values()} | ({len(proprio)} if proprio is not None else set())
    if len(counts) != 1:
        raise ValueError(f"one wrist frame and one proprio row per frame: got {len(frames['primary'])} frames, "
                         f"{len(frames.get('wrist', []))} wrist frames, {0 if proprio is None else len(proprio)} proprio rows")
    device, dtype = resolve_placement(args.device, args.dtype)
    policy = policy_for(family.load(args.checkpoint, dtype=dtype, device=device), setting=settings[0][1])

    def records():
        for t in range(len(frames["primary"])):
            images = {camera: frames[camera][t] for camera in policy.cameras}
            policy.infer(Observation(images, args.instruction, None if proprio is None else proprio[t], args.unnorm_key))
            yield policy.last.to_json()

    def line(record: dict) -> str:
        if "chunk" in record:
            first = " ".join(f"{a:+.4f}" for a in record["chunk"][0])
            return (f"query {record['step']:3d}  {record['ms']:7.1f} ms  {record['flops'] / 1e9:7.2f} GFLOPs  "
                    f"{len(record['chunk'])} actions, the first {first}")
        reused = ", ".join(f"{t} {n}" for t, n in record["reused"].items())
        action = " ".join(f"{a:+.4f}" for a in record["action"])
        return (f"step {record['step']:3d} {'key' if record['keyframe'] else '   '}  reused {reused}  "
                f"{record['ms']:7.1f} ms  {record['flops'] / 1e9:7.2f} GFLOPs  action {action}")

    unit, units = ("step", "steps") if policy.chunk_size == 1 else ("query", "queries")
    _print_queries(records(), args.json, line, unit, units)
    if not args.json and policy.fusion is not None and policy.chunk_size == 1:
        print(f"fusion rate {policy.stats.fusion_rate:.1%} over {policy.stats.queries} queries")
    return 0


if __name__ == "__main__":
    sys.exit(main())
