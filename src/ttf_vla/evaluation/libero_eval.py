"""`ttf-vla eval libero`: plan the paired episodes, check everything up front, run, store, report."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..envs.perturb import parse_perturbation_list
from ..envs.protocols import LiberoProtocol, protocol_named
from ..envs.simulator import check_simulator, describe_stack
from ..settings import parse_setting_list
from ..models.defaults import recorded_path
from ..models.checkpoints import weights_fingerprint
from ..policies import check_setting, family_of, inspect_any_checkpoint, libero_protocol_of, unnorm_keys_of
from ..runs.processes import exclusive
from .episode import SEED, EpisodeSpec, ModelSource
from ..runs.progress import Progress, duration
from .store import ResultsStore, episode_key

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


@dataclass
class EvalConfig:
    checkpoint: str
    suites: list[str]
    settings: list[str]
    out: str
    trials: int = 20
    first_init: int = 0  # trials are initial states first_init .. first_init + trials - 1
    tasks: list[int] | None = None  # None = every task of the suite
    workers: int = 1
    max_steps: int | None = None  # cap below the suite's budget, for quick runs
    center_crop: bool | None = None  # None: the protocol's (OpenVLA's: on; openpi's has none); False: off
    seed: int = SEED
    resolution: int = 256
    dtype: str = "fp32"
    device: str = "cpu"
    video: bool = False
    allow_errors: bool = False
    allow_sim_drift: bool = False  # run on a simulator stack that is not the benchmark's (the report marks it)
    perturb: list[str] = field(default_factory=list)  # perturbation labels (envs.perturb): one more arm each
    perturb_only: bool = False  # run the perturbed arms alone, without the unperturbed one
    extra: dict = field(default_factory=dict)


def parse_tasks(text: str | None) -> list[int] | None:
    """`0-9`, `0,3,5`, `2-4,7`, or None / `all`."""
    if text is None or text.strip() in ("", "all"):
        return None
    tasks: list[int] = []
    for part in text.split(","):
        low, sep, high = part.strip().partition("-")
        try:
            tasks.extend(range(int(low), int(high) + 1) if sep else [int(low)])
        except ValueError:
            raise ValueError(f"--tasks {text!r}: expected indices like 0-9 or 0,3,5") from None
    return sorted(set(tasks))


def plan(config: EvalConfig) -> list[EpisodeSpec]:
    """Every (suite, task, init state, setting), checked against the benchmark and the checkpoint first."""
    from ..envs import tasks as benchmark

    parsed = parse_setting_list(",".join(config.settings))  # read once; each worker reads its labels once more
    settings = [label for label, _ in parsed]
    if len(set(settings)) != len(settings):
        raise ValueError(f"--ttf lists a setting twice: {settings}")
    if config.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {config.trials}")
    if config.first_init < 0:
        raise ValueError(f"--first-init must be >= 0, got {config.first_init}")
    perturbations = [p.label for p in parse_perturbation_list(",".join(config.perturb))] if config.perturb else []
    if config.perturb_only and not perturbations:
        raise ValueError("--perturb-only needs --perturb: without perturbations there is no arm left to run")
    arms = perturbations if config.perturb_only else ["", *perturbations]
    model_config = inspect_any_checkpoint(config.checkpoint)
    libero = protocol_named(libero_protocol_of(model_config))  # the family's declared protocol
    center_crop = libero.check_center_crop(config.center_crop)
    keys = unnorm_keys_of(model_config)  # None: one set of statistics, no key to pick per suite
    for label, setting in parsed:  # a setting that cannot run on this model fails here, not in every episode
        try:
            check_setting(setting, model_config)
        except ValueError as error:
            raise ValueError(f"--ttf {label}: {error}") from None
    known = benchmark.list_suites()
    specs = []
    for suite in config.suites:
        if suite not in known:
            raise ValueError(f"unknown suite {suite!r}; this LIBERO install has: {', '.join(sorted(known))}")
        unnorm_key = None if keys is None else benchmark.unnorm_key_for_suite(keys, suite)
        budget = benchmark.max_steps(suite)
        steps = min(budget, config.max_steps) if config.max_steps else budget
        tasks = benchmark.suite_tasks(suite)
        chosen = config.tasks if config.tasks is not None else [t.index for t in tasks]
        for task in chosen:
            if not 0 <= task < len(tasks):
                raise ValueError(f"task {task} is out of range for {suite} (0..{len(tasks) - 1})")
            if tasks[task].num_init_states < config.first_init + config.trials:
                raise ValueError(
                    f"{suite} task {task} has {tasks[task].num_init_states} initial states, fewer than --trials {config.trials}"
                    + (f" from initial state {config.first_init}" if config.first_init else "")
                )
            for init in range(config.first_init, config.first_init + config.trials):
                for arm in arms:
                    for setting in settings:
                        specs.append(EpisodeSpec(
                            suite, task, init, setting, steps, unnorm_key, center_crop, config.seed, config.resolution, arm,
                            libero.name,
                        ))
    return specs


def libero_protocol(config: EvalConfig) -> LiberoProtocol:
    """The LIBERO protocol the checkpoint's family declares (policies.registry)."""
    return protocol_named(family_of(config.checkpoint).libero)


def protocol(config: EvalConfig, simulator: dict | None = None) -> dict:
    libero = libero_protocol(config)
    return {
        "simulator": simulator,
        "checkpoint": recorded_path(config.checkpoint, config.out),  # by name or relative; `weights` identifies it
        "weights": weights_fingerprint(config.checkpoint),
        "protocol": {**libero.to_dict(), "env_seed": libero.seed_for(config.seed)},  # the seed the envs get
        "dtype": config.dtype,
        "max_steps": config.max_steps,
        "center_crop": libero.check_center_crop(config.center_crop),
        "seed": config.seed,
        "resolution": config.resolution,
        "suites": config.suites,
        "settings": config.settings,
        "trials": config.trials,
        "first_init": config.first_init,
        "tasks": config.tasks,
        "workers": config.workers,
        "perturb": config.perturb,
        "perturb_only": config.perturb_only,
        **config.extra,
    }


def evaluate(config: EvalConfig, executor=None) -> ResultsStore:
    """Run every planned episode not already in `out/episodes.jsonl`; return the store."""
    simulator = check_simulator(config.allow_sim_drift)  # before anything else: every figure depends on it
    specs = plan(config)
    with exclusive(config.out, "ttf-vla eval libero"):
        return _run_planned(config, specs, simulator, executor)


def dry_run(config: EvalConfig, parallel: int | None = None) -> str:
    """What `evaluate` would do, checked as it checks (simulator, plan, a resume's protocol), without running or
    writing anything: the episodes planned, those `out` holds per arm, and a rough time left with `parallel`
    episodes at once (default: the workers)."""
    parallel = parallel or config.workers
    simulator = check_simulator(config.allow_sim_drift)
    specs = plan(config)
    store = ResultsStore(config.out, read_only=True)
    store.check_protocol(protocol(config, simulator))
    finished = _finished(store, specs)
    arms: dict[tuple, list[int]] = {}  # (suite, perturb) of the episode key: [done, planned]
    for key in (s.key for s in specs):
        arms.setdefault((key[0], key[4]), [0, 0])[1] += 1
    for key in map(episode_key, finished):
        arms[(key[0], key[4])][0] += 1
    left = len(specs) - len(finished)
    text = [f"{config.out}: {len(finished)} of {len(specs)} planned episodes done, {left} to run "
            f"({sum(bool(l['success']) for l in finished)} successes, {sum(l.get('error') is not None for l in finished)} errors so far)"]
    text += [f"  {suite} {perturb or 'clean'}: {done}/{total}" for (suite, perturb), (done, total) in arms.items()]
    libero = libero_protocol(config)
    text.append("  " + libero.describe(config.seed, libero.check_center_crop(config.center_crop)))
    # This plan's own episodes when it has some: an arm whose episodes fail runs all its steps, slower than the folder.
    timed, source = finished, "this plan's"
    if not any(line.get("episode_s") for line in finished):
        timed, source = store.lines, "from this folder"
    ran = [line["episode_s"] for line in timed if line.get("episode_s")]
    if left and ran:
        mean = sum(ran) / len(ran)
        text.append(f"  time left: about {duration(mean * left / parallel)} (h:mm:ss), {parallel} at once, at the {len(ran)} "
                    f"episodes' mean of {mean:.0f} s ({source}; failing episodes run longer)")
    return "\n".join(text)


def _finished(store: ResultsStore, specs: list) -> list[dict]:
    """The store's episodes that belong to this plan."""
    planned = {s.key for s in specs}
    return [line for line in store.lines if episode_key(line) in planned]


def _run_planned(config: EvalConfig, specs: list, simulator: dict, executor) -> ResultsStore:
    from .local import run_local

    store = ResultsStore(config.out)
    store.check_protocol(protocol(config, simulator))
    done = store.done()
    pending = [s for s in specs if s.key not in done]
    finished = _finished(store, specs)
    progress = Progress(
        len(specs),
        done=len(finished),
        successes=sum(bool(line["success"]) for line in finished),
        errors=sum(line.get("error") is not None for line in finished),
    )
    if finished:
        store.log(f"resuming: {len(finished)} of {len(specs)} episodes already done")
    progress.render("starting" if pending else "nothing left to run")

    def on_result(line: dict) -> None:
        if line.get("simulator") != simulator and not line.get("error"):
            # A worker elsewhere (a Ray node) on another stack: its episode is not this run's benchmark.
            line.update(success=False, error=f"SimulatorDrift: the worker ran {describe_stack(line.get('simulator'))}, "
                        f"not this run's {describe_stack(simulator)}")
        store.append(line)
        label = f"{line['suite']} t{line['task']} i{line['init_state']} {line['setting']}"
        describe = getattr(executor, "describe", None)  # e.g. the Ray executor's "actors 2/2 alive"
        progress.update(line, f"{label} | {describe()}" if describe else label)

    video_dir = str(Path(config.out) / "videos") if config.video else None
    source = ModelSource(str(config.checkpoint), config.dtype, config.device)
    try:
        (executor or run_local)(pending, source, config.workers, on_result, video_dir=video_dir)
    finally:
        progress.close()
    return store
