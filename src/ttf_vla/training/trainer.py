"""Behaviour cloning of a small OpenVLA (or OpenVLA-OFT, `arch="oft"`) on scripted demonstrations, on the
CPU, resumable.

    OUT/train_state.pt   model, optimiser, sampler RNG and step: rerun the same command to continue
    OUT/train_log.jsonl  one line per log interval (loss, token accuracy or OFT's gripper accuracy, samples/s)
    OUT/checkpoint/      the model in the OpenVLA (or OFT) checkpoint layout (bf16), rewritten at every save
    OUT/train.json       how it was made: config, data, seeds, time, throughput
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..models.openvla.actions import ActionTokenizer
from ..models.openvla.checkpoint import load_checkpoint, save_checkpoint
from ..models.openvla.processor import ImageProcessor
from ..models.openvla.tiny import SIZES, build_model, small_config
from ..models.openvla.tiny_tokenizer import tiny_prompt_tokenizer
from ..models.checkpoints import weights_fingerprint
from ..models.defaults import recorded_location, recorded_path
from ..demos.store import parse_task_indices
from ..runs.jsonl import append_line, read_lines
from ..reuse import VLACacheConfig
from .augment import OPENVLA, Photometric, photometric
from .data import check_demo_simulators, demo_roots, episodes_digest, load_demos, select_episodes
from .objective import action_logits, batch_sequences, crops, soft_token_loss
from .widen import widen_state_dict

STATE_FILE = "train_state.pt"
LOG_FILE = "train_log.jsonl"
INFO_FILE = "train.json"
PATH_FIELDS = ("init", "align_to")  # settings that name a checkpoint folder
CHECKPOINT_DIR = "checkpoint"
FRAMES_DIR = "frames"  # the demonstrations' frames, memory-mapped while the run trains (frames.stack_frames)
SHARD_BYTES = 16 * 1024**2  # git-friendly shard files


PRECISIONS = ("fp32", "bf16")
ARCHS = ("openvla", "oft")  # OFT: L1 on 8-step chunks from both cameras and the proprio (training.oft)


def bf16_is_native() -> bool:
    """Whether this CPU runs bf16 autocast natively (AVX512-BF16 or AMX); without them PyTorch emulates it."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def bf16_warning(precision: str) -> str | None:
    """A warning when bf16 autocast would be emulated: a CPU without AVX512-BF16 or AMX runs it many times
    slower than fp32 (an AVX2 EPYC here: over 20x), which no progress bar makes obvious."""
    if precision != "bf16" or bf16_is_native():
        return None
    return (f"warning: --precision bf16 on a CPU without AVX512-BF16 or AMX ({torch.backends.cpu.get_cpu_capability()}) "
            "is emulated, far slower than fp32 (over 20x measured on an AVX2 CPU); --precision fp32 trains the same model "
            "in fp32 arithmetic")


@dataclass(frozen=True)
class TrainConfig:
    arch: str = "openvla"
    size: str = "libero-small"
    steps: int = 3000
    batch_size: int = 32
    lr: float = 5e-4
    min_lr_ratio: float = 0.1  # cosine decay ends at lr * this
    warmup: int = 100
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    label_sigma: float = 1.0  # action bins; 0 = one-hot targets
    crop_scale: float = 0.9  # random crops of this area; evaluation takes the centre one
    # Photometric jitter of OpenVLA's fine-tuning (training.augment), applied after the crop; 0 turns one off.
    brightness: float = OPENVLA.brightness
    contrast: float = OPENVLA.contrast
    saturation: float = OPENVLA.saturation
    hue: float = OPENVLA.hue
    seed: int = 0
    save_every: int = 250
    log_every: int = 25
    val_every_nth_episode: int = 20  # every n-th episode is held out to measure generalisation; 0 = none
    unnorm_key: str = "libero_object_no_noops"
    threads: int = 2
    init: str = ""  # a checkpoint to start from: the same size, or one to widen into it; "" = random weights
    precision: str = "fp32"  # "bf16": bfloat16 autocast for the forward pass (weights and optimizer stay fp32)
    tasks: str = ""  # comma-separated task indices to train on; "" = every task in the demos folders
    task_weights: str = ""  # e.g. "3=3": task 3's samples drawn 3 times as often as the others' (weight 1)
    task_folders: str = ""  # e.g. "3=demos-bbq+dagger4": task 3's episodes from those --demos folders alone
    align_to: str = ""  # a teacher checkpoint: learn its answers on the twin frames (training.align); --init defaults to it

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ValueError(f"unknown size {self.size!r}; accepted: {', '.join(SIZES)}")
        for name in ("steps", "batch_size", "save_every", "log_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        self.task_list()  # validates
        self.weights()  # validates
        self.folders()  # validates
        self.photometric  # validates
        if self.align_to:
            if self.arch != "openvla":
                raise ValueError(f"align_to aligns an OpenVLA model's towers to a teacher; arch {self.arch!r} is not one")
            if self.photometric.enabled:
                raise ValueError("align_to learns from centre crops without jitter (the teacher answers each frame once): "
                                 "pass --brightness 0 --contrast 0 --saturation 0 --hue 0 with --align-to")
            if not self.init:
                object.__setattr__(self, "init", self.align_to)  # the student starts as the teacher

    @property
    def photometric(self) -> Photometric:
        return Photometric(self.brightness, self.contrast, self.saturation, self.hue)

    def task_list(self) -> tuple[int, ...] | None:
        """The tasks to train on, or None for all."""
        if not self.tasks.strip():
            return None
        values = parse_task_indices(self.tasks)
        if any(v < 0 for v in values):
            raise ValueError(f"task indices are >= 0, got {self.tasks!r}")
        return values

    def weights(self) -> dict[int, float]:
        """{task: sampling weight} from `task_weights` ("3=3,5=0.5"); tasks not named weigh 1."""
        weights = {}
        for item in (part.strip() for part in self.task_weights.split(",")):
            if not item:
                continue
            task, _, value = item.partition("=")
            try:
                task_index, weight = int(task), float(value)
            except ValueError:
                task_index, weight = -1, float("nan")
            if task_index < 0 or not weight > 0 or weight == float("inf"):
                raise ValueError(f"task_weights {self.task_weights!r}: write task=weight with a task index >= 0 and a "
                                 f"weight > 0, e.g. 3=3")
            weights[task_index] = weight
        return weights

    def folders(self) -> dict[int, set[str]]:
        """{task: names of the --demos folders its episodes come from} from `task_folders`
        ("3=demos-bbq+dagger4,1=dagger3"); tasks not named come from every folder."""
        folders = {}
        for item in (part.strip() for part in self.task_folders.split(",")):
            if not item:
                continue
            task, _, names = item.partition("=")
            chosen = {n.strip() for n in names.split("+") if n.strip()}
            if not task.strip().isdigit() or not chosen:
                raise ValueError(f"task_folders {self.task_folders!r}: write task=folder+folder with a task index >= 0 "
                                 f"and --demos folders named by their last path component, e.g. 3=demos-bbq+dagger4")
            folders[int(task)] = chosen
        return folders

    def lr_at(self, step: int) -> float:
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        progress = min(1.0, (step - self.warmup) / max(1, self.steps - self.warmup))
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


# Noise on the duplicated channels of a widened --init (relative to each tensor's std), so the twins part.
WIDEN_NOISE = 0.01
# What may differ when a run is resumed: anything else would silently train another model.
# task_folders only selects episodes, which the data digest checks.
RESUMABLE_FIELDS = {"steps", "save_every", "log_every", "threads", "precision", "task_folders"}
# What a run saved before a field existed did; other new fields did what their default does.
BEFORE_FIELD = {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0, "hue": 0.0}


def scaled_reuse_layers(depth: int) -> tuple[int, ...]:
    """VLA-Cache's layers 2/6/9/11 of 32 at the same relative depths of a `depth`-layer decoder; layer 0
    always recomputes, as layers 0-1 do in the 7B model (3 layers: (1,); 12 layers: (1, 2, 3, 4))."""
    base = VLACacheConfig().reuse_layers
    return tuple(sorted({min(depth - 1, max(1, round(layer * depth / 32))) for layer in base}))


class Trainer:
    METRIC = "token_acc"  # what each log line and validation report beside the loss

    def __init__(self, demos: str | Path | list, out: str | Path, config: TrainConfig, stream=None,
                 allow_sim_drift: bool = False):
        self.config = config
        self.out = Path(out)
        self.stream = stream or sys.stderr
        warning = bf16_warning(config.precision)
        if warning:
            print(warning, file=self.stream, flush=True)
        torch.set_num_threads(config.threads)
        self.demos = demo_roots(demos)
        self.simulators, warnings = check_demo_simulators(self.demos, allow_sim_drift)  # before any frame is read
        for line in warnings:
            print(line, file=self.stream, flush=True)
        self.data = self.load_data()
        self.tokenizer = tiny_prompt_tokenizer()
        self.processor = ImageProcessor()
        self.prompts = [self.tokenizer.prompt_ids(text) for text in self.data.instructions]
        n = config.val_every_nth_episode
        is_val = (self.data.episode_index % n == n - 1) if n else torch.zeros(len(self.data), dtype=torch.bool)
        self.train_index = torch.nonzero(~is_val).squeeze(1)
        self.val_index = torch.nonzero(is_val).squeeze(1)
        weights = config.weights()
        self.sample_weights = None  # uniform over the training samples unless some task weighs more or less
        if weights:
            per_task = self.data.task_index[self.train_index]
            self.sample_weights = torch.ones(per_task.numel(), dtype=torch.float64)
            for task, weight in weights.items():
                self.sample_weights[per_task == task] = weight
        base = small_config(config.size)
        # TTF reads the 7B model's layer 15 of 32, a middle layer, and VLA-Cache drops tokens at its layers
        # 2/6/9/11: this model states its own, at the same relative depths.
        depth = base.text.num_hidden_layers
        model_config = base.replace(norm_stats=self.data.norm_stats, ttf_attention_layer=depth // 2,
                                    vla_cache_reuse_layers=scaled_reuse_layers(depth))
        self.model = self.build_model(model_config).train()
        if config.init:
            self._load_init(config.init)
        decay = [p for n, p in self.model.named_parameters() if p.ndim >= 2]
        no_decay = [p for n, p in self.model.named_parameters() if p.ndim < 2]
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=config.lr, betas=(0.9, 0.95),
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        self.elapsed = 0.0
        tokens = ActionTokenizer()
        self.lowest_id = int(tokens.vocab_base - tokens.bin_centers.shape[0])
        self.highest_id = int(tokens.vocab_base - 1)
        self._resume()

    # ----------------------------------------------------------------- what the architecture decides
    def load_data(self):
        c = self.config
        return load_demos(self.demos, c.unnorm_key, c.task_list(), c.folders(), self.out / FRAMES_DIR, self.stream)

    def build_model(self, model_config):
        return build_model(model_config, seed=self.config.seed)

    def save_model(self, model, path: Path) -> None:
        save_checkpoint(model, path, self.tokenizer, self.processor, self.data.norm_stats, max_shard_bytes=SHARD_BYTES)

    def loss_on(self, index: torch.Tensor, augment: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """The loss of samples `index` and the metric beside it (token accuracy)."""
        targets = self.data.action_tokens[index]
        rows, lengths = batch_sequences([self.prompts[i] for i in self.data.prompt_index[index].tolist()], targets, self.model.config.pad_token_id)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
            logits = action_logits(self.model, self.pixels(self.data.frames[index], augment), rows, lengths)
        loss = soft_token_loss(logits, targets, self.config.label_sigma, self.lowest_id, self.highest_id)
        accuracy = (logits.argmax(-1) == targets).float().mean()
        return loss, accuracy

    # ----------------------------------------------------------------- state
    def _load_init(self, path: str) -> None:
        start = load_checkpoint(path, dtype=torch.float32)
        ours, theirs = self.model.state_dict(), start.model.state_dict()
        if set(ours) == set(theirs) and all(theirs[k].shape == ours[k].shape for k in ours):
            self.model.load_state_dict(theirs)
            return
        try:  # a narrower checkpoint of the same architecture starts the wider model as its exact copy
            widened = widen_state_dict(theirs, ours, WIDEN_NOISE, torch.Generator().manual_seed(self.config.seed))
        except ValueError as e:
            raise ValueError(f"--init {path} is neither a {self.config.size!r} checkpoint nor a narrower one that "
                             f"widens into it: {e}") from None
        self.model.load_state_dict(widened)
        print(f"widened {path} into {self.config.size} (every vision channel duplicated)", file=self.stream)

    def _resume(self) -> None:
        path = self.out / STATE_FILE
        if not path.is_file():
            return
        state = torch.load(path, map_location="cpu", weights_only=False)
        check_resumable(self.out, state, self.config, self.data.digest)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.step, self.elapsed = state["step"], state["elapsed_s"]
        _drop_log_after(self.out / LOG_FILE, self.step)
        print(f"resuming {self.out} at step {self.step}", file=self.stream)

    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        state = {
            "config": dataclasses.asdict(self.config),
            "data_digest": self.data.digest,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "elapsed_s": self.elapsed,
        }
        partial = self.out / f"{STATE_FILE}.partial"
        torch.save(state, partial)
        partial.replace(self.out / STATE_FILE)  # a kill mid-save keeps the previous state
        self.write_checkpoint()

    def write_checkpoint(self) -> Path:
        target = self.out / CHECKPOINT_DIR
        partial = self.out / f"{CHECKPOINT_DIR}.partial"
        self.save_model(copy.deepcopy(self.model).to(torch.bfloat16), partial)
        if target.exists():
            old = self.out / f"{CHECKPOINT_DIR}.old"
            target.replace(old)
            partial.replace(target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            partial.replace(target)
        return target

    # ----------------------------------------------------------------- batches
    def pixels(self, frames: torch.Tensor, augment: bool) -> torch.Tensor:
        rgb = frames.permute(0, 3, 1, 2).float() / 255.0
        rgb = crops(rgb, self.config.crop_scale, self.generator, centre=not augment)
        if augment and self.config.photometric.enabled:
            rgb = photometric(rgb, self.config.photometric, self.generator)
        return self.processor.normalize(rgb)

    def _sample(self, batch: int) -> torch.Tensor:
        if self.sample_weights is None:
            return self.train_index[torch.randint(self.train_index.numel(), (batch,), generator=self.generator)]
        return self.train_index[torch.multinomial(self.sample_weights, batch, replacement=True, generator=self.generator)]

    @torch.no_grad()
    def validate(self, limit: int = 256) -> dict:
        """The held-out figures (`held_out`) on up to `limit` held-out samples, spread evenly over them."""
        if self.val_index.numel() == 0:
            return {}
        self.model.eval()
        try:
            return self.held_out(self.val_index[torch.linspace(0, self.val_index.numel() - 1,
                                                                min(limit, self.val_index.numel())).long()])
        finally:
            self.model.train()

    def held_out(self, index: torch.Tensor) -> dict:
        losses, accs = [], []
        for chunk in index.split(self.config.batch_size):
            loss, acc = self.loss_on(chunk, augment=False)
            losses.append(float(loss) * len(chunk))
            accs.append(float(acc) * len(chunk))
        return {"val_loss": round(sum(losses) / len(index), 4), f"val_{self.METRIC}": round(sum(accs) / len(index), 4)}

    # ----------------------------------------------------------------- loop
    def train(self, max_minutes: float | None = None, started: float | None = None) -> dict:
        """Train to `config.steps`; with `max_minutes`, save and stop at the first log step that long after
        `started` (a `time.monotonic()`; default now: give the command's start so loading the data counts)."""
        c = self.config
        if self.step >= c.steps:
            print(f"{self.out} is already trained to step {self.step} (of {c.steps})", file=self.stream)
            return self.finish()
        start = time.monotonic() if started is None else started
        window_start, window_samples, window_loss, window_acc, window_n = time.monotonic(), 0, 0.0, 0.0, 0
        log = self.out / LOG_FILE
        self.out.mkdir(parents=True, exist_ok=True)
        while self.step < c.steps:
            for group in self.optimizer.param_groups:
                group["lr"] = c.lr_at(self.step)
            index = self._sample(c.batch_size)
            loss, acc = self.loss_on(index, augment=True)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
            self.optimizer.step()
            self.step += 1
            window_samples += self.rows_per_step()
            window_loss, window_acc, window_n = window_loss + loss.item(), window_acc + acc.item(), window_n + 1
            saving = self.step % c.save_every == 0 or self.step == c.steps
            if saving or self.step % c.log_every == 0:
                now = time.monotonic()
                self.elapsed += now - window_start
                line = {"step": self.step, "loss": round(window_loss / window_n, 4), self.METRIC: round(window_acc / window_n, 4),
                        "lr": c.lr_at(self.step - 1), "samples_per_s": round(window_samples / (now - window_start), 2),
                        "elapsed_s": round(self.elapsed, 1)}
                out_of_time = max_minutes is not None and (now - start) / 60 >= max_minutes and self.step < c.steps
                if saving or out_of_time:
                    line.update(self.validate())
                    self.save()
                append_line(log, line)
                self._progress(line)
                if out_of_time:
                    print(f"\nstopped at step {self.step} after --max-minutes {max_minutes}; run the same command to resume", file=self.stream)
                    return self.write_info()
                window_start, window_samples, window_loss, window_acc, window_n = time.monotonic(), 0, 0.0, 0.0, 0
        return self.finish()

    def finish(self) -> dict:
        """train.json of the finished run; its frame files go (a resume needs them, a finished run does not)."""
        shutil.rmtree(self.out / FRAMES_DIR, ignore_errors=True)
        return self.write_info()

    def _progress(self, line: dict) -> None:
        c = self.config
        eta = (c.steps - self.step) * self.rows_per_step() / max(line["samples_per_s"], 1e-9)
        metric, name = self.METRIC, self.METRIC.replace("_acc", " acc")
        val = f" | val acc {line[f'val_{metric}']:.3f}" if f"val_{metric}" in line else ""
        print(f"[{self.step}/{c.steps}] loss {line['loss']:.3f} | {name} {line[metric]:.3f}{val} | "
              f"{line['samples_per_s']:.1f} samples/s | ETA {int(eta) // 60}m{int(eta) % 60:02d}s", file=self.stream, flush=True)

    def rows_per_step(self) -> int:
        """Frames one step learns from (`samples_per_s` counts them)."""
        return self.config.batch_size

    def extra_info(self) -> dict:
        """What train.json records beside the common fields (the objective's own)."""
        return {}

    def write_info(self) -> dict:
        config = dataclasses.asdict(self.config)
        for name in PATH_FIELDS:  # by name or relative to this run's folder, each with its weights' fingerprint
            if config[name]:
                config[name] = recorded_path(config[name], self.out)
        info = {
            "config": config,
            "weights": {name: weights_fingerprint(getattr(self.config, name)) for name in PATH_FIELDS if getattr(self.config, name)},
            "step": self.step,
            "train_seconds": round(self.elapsed, 1),
            "data": {"folders": [recorded_path(d, self.out) for d in self.demos], "episodes": self.data.episodes, "samples": len(self.data), "train_samples": int(self.train_index.numel()),
                     "val_samples": int(self.val_index.numel()), "instructions": self.data.instructions, "digest": self.data.digest,
                     "simulators": {recorded_path(d, self.out): stack for d, stack in self.simulators.items()}},
            "parameters": sum(p.numel() for p in self.model.parameters()),
            "torch": torch.__version__,
            "threads": self.config.threads,
            "cpu_count": os.cpu_count(),
            **self.extra_info(),
        }
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / INFO_FILE).write_text(json.dumps(info, indent=2))
        return info


def _drop_log_after(log: Path, step: int) -> None:
    """Drop the lines a killed run logged past its last save (the resume trains those steps again), and a line
    torn by the kill."""
    lines = read_lines(log)
    kept = [line for line in lines if line["step"] <= step]
    if len(kept) < len(lines):
        partial = log.with_name(f"{log.name}.partial")
        partial.write_text("".join(json.dumps(line, sort_keys=True) + "\n" for line in kept))
        partial.replace(log)


def _changed_settings(old: dict, config: TrainConfig, out: Path) -> list[str]:
    """'name: old -> new' for each setting a resumed run may not change (a checkpoint by the folder it names:
    train.json records those relative to the run's folder)."""
    defaults = {**dataclasses.asdict(TrainConfig()), **BEFORE_FIELD}  # for fields added since the run started

    def same(key: str, before, now) -> bool:
        if key in PATH_FIELDS and before and now:
            return recorded_location(before, out) == Path(now).resolve()
        return before == now

    return [f"{k}: {old.get(k, defaults[k])!r} -> {v!r}" for k, v in sorted(dataclasses.asdict(config).items())
            if k not in RESUMABLE_FIELDS and not same(k, old.get(k, defaults[k]), v)]


def check_resumable(out: Path, state: dict, config: TrainConfig, digest: str) -> None:
    """Refuse to resume `out`'s saved `state` with other settings or on other episodes (`digest`)."""
    changed = _changed_settings(state["config"], config, Path(out))
    if changed:
        raise ValueError(f"{out} holds a run with different settings ({', '.join(changed)}); "
                         f"resume with the same settings or use another --out")
    if state["data_digest"] != digest:
        raise ValueError(f"{out} was trained on other demonstrations (digest {state['data_digest']}, these are {digest})")


def finished_run(demos: str | Path | list, out: str | Path, config: TrainConfig) -> dict | None:
    """The train.json of a run in `out` that already trained these settings to `config.steps` on these
    episodes, else None; it reads no frames, so a finished stage of a rerun recipe costs seconds."""
    path = Path(out) / INFO_FILE
    if not path.is_file():
        return None
    info = json.loads(path.read_text())
    if info["step"] != config.steps or _changed_settings(info["config"], config, Path(out)):
        return None
    return info if selected_digest(demos, config) == info["data"]["digest"] else None


def selected_digest(demos: str | Path | list, config: TrainConfig) -> str:
    """The digest of the episodes `config` trains on in `demos`, found without reading a frame."""
    return episodes_digest(p for _, p in select_episodes(demo_roots(demos), config.task_list(), config.folders()))


