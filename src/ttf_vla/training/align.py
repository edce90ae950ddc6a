"""Drift alignment (`train --align-to TEACHER`): a copy of a model learns to give, on a frame in another look,
the answers the teacher gives on the same state in its own look.

The demos hold twin frames (`demos collect --twin-look`): each state rendered in LIBERO's look and in, say,
MuJoCo 3.17's. The student's towers and projector train, its decoder stays frozen, towards the teacher's
patch tokens (squared error, over their variance) and action-bin distributions (KL, teacher-forced with the
teacher's greedy tokens) on the clean frame, from the twin frame and from the clean frame itself, so the
clean look stays where it was. Centre crops without jitter, evaluation's view: the teacher's answers are
computed once, cached in OUT/teacher.pt until the run finishes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..models.defaults import recorded_path
from ..demos.store import read_manifest
from ..models.openvla.actions import ACTION_DIM
from ..models.openvla.checkpoint import load_checkpoint
from .data import read_labels, row_indices
from .frames import stack_frames
from .objective import action_logits_of_patches, batch_sequences, patch_tokens
from .trainer import FRAMES_DIR, Trainer

TEACHER_FILE = "teacher.pt"
SCALE_ROWS = 2000  # training rows whose patch-token variance scales the squared error
TEACHER_CHUNK = 32


@dataclass
class PairData:
    frames: torch.Tensor  # [M, H, W, 3] uint8, the teacher's look
    twin_frames: torch.Tensor  # [M, H, W, 3] uint8, the same states in the twin look
    prompt_index: torch.Tensor
    episode_index: torch.Tensor
    task_index: torch.Tensor
    instructions: list[str]
    norm_stats: dict  # the teacher's: the frozen decoder's action tokens keep their meaning
    episodes: int
    digest: str
    twin_looks: dict[str, str]  # {demos folder: its twin look}

    def __len__(self) -> int:
        return self.frames.shape[0]


class AlignTrainer(Trainer):
    """`Trainer` for the alignment: each step takes `batch_size` twin frames and half as many clean ones."""

    METRIC = "drift_agree"  # greedy action tokens equal to the teacher's, on the twin frames

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.tokens, self.logp, self.patches, self.scale = self._teacher_answers()
        del self.teacher

    # ----------------------------------------------------------------- what the objective decides
    def load_data(self) -> PairData:
        c = self.config
        looks = {str(root): read_manifest(root).get("twin_look", "") for root in self.demos}
        lacking = [root for root, look in looks.items() if not look]
        if lacking:
            raise ValueError(f"--align-to learns from twin frames, which {', '.join(lacking)} do not hold: collect with "
                             "`ttf-vla demos collect --twin-look texture:marked=1` (docs/training.md section 5)")
        self.teacher = load_checkpoint(c.align_to, dtype=torch.float32)
        paths, episodes, instructions, digest = read_labels(self.demos, c.task_list(), c.folders())
        stacked = stack_frames(paths, [len(e.actions) for e in episodes], ("frames", "twin_frames"), digest,
                               self.out / FRAMES_DIR, self.stream)
        return PairData(stacked["frames"], stacked["twin_frames"], instructions=instructions,
                        norm_stats=self.teacher.norm_stats, episodes=len(paths), digest=digest, twin_looks=looks,
                        **row_indices(episodes, instructions))

    def build_model(self, model_config):
        model = super().build_model(model_config)
        for name, parameter in model.named_parameters():
            parameter.requires_grad_(name.startswith(("vision_backbone.", "projector.")))
        return model

    def loss_on(self, index: torch.Tensor, augment: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Patch-token error plus bin KL, from the twin frames of `index` and the clean frames of its first half;
        the metric is the agreement on the twin frames. Centre crops whatever `augment` says (see the module)."""
        drift = self.distance(index, self.data.twin_frames)
        clean = self.distance(index[: self._clean_rows(len(index))], self.data.frames)
        return drift[0] + drift[1] + clean[0] + clean[1], drift[2]

    def rows_per_step(self) -> int:
        return self.config.batch_size + self._clean_rows(self.config.batch_size)

    @staticmethod
    def _clean_rows(twin_rows: int) -> int:
        return max(1, twin_rows // 2)

    def distance(self, index: torch.Tensor, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(patch-token error over the teacher's variance, KL of the bin distributions, greedy agreement) of the
        student on `frames[index]` against the teacher's answers on the clean frames of `index`."""
        rows, lengths = self._rows(index, self.tokens[index])
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
            patches = patch_tokens(self.model, self.pixels(frames[index], augment=False))
            logits = self._bins(action_logits_of_patches(self.model, patches, rows, lengths))
        error = ((patches.float() - self.patches[index].float()) ** 2).mean() / self.scale
        logp = F.log_softmax(logits.float(), -1)
        kl = F.kl_div(logp, self.logp[index].float(), log_target=True, reduction="none").sum(-1).mean()
        agree = (logp.argmax(-1) + self.lowest_id == self.tokens[index]).float().mean()
        return error, kl, agree

    def held_out(self, index: torch.Tensor) -> dict:
        """Patch-token error, KL and agreement in both looks, and their loss."""
        sums = {}
        for chunk in index.split(self.config.batch_size):
            for look, frames in (("drift", self.data.twin_frames), ("clean", self.data.frames)):
                for name, value in zip(("error", "kl", "agree"), self.distance(chunk, frames)):
                    sums[f"{look}_{name}"] = sums.get(f"{look}_{name}", 0.0) + float(value) * len(chunk)
        mean = {k: v / len(index) for k, v in sums.items()}
        loss = sum(mean[f"{look}_{name}"] for look in ("drift", "clean") for name in ("error", "kl"))
        return {"val_loss": round(loss, 4), **{f"val_{k}": round(v, 4) for k, v in mean.items()}}

    def finish(self) -> dict:
        (self.out / TEACHER_FILE).unlink(missing_ok=True)
        return super().finish()

    def extra_info(self) -> dict:
        return {"align": {"teacher": recorded_path(self.config.align_to, self.out),
                          "twin_looks": {recorded_path(d, self.out): look for d, look in self.data.twin_looks.items()},
                          "trained": "vision_backbone, projector (the decoder frozen)"}}

    # ----------------------------------------------------------------- the teacher's answers
    def _rows(self, index: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        prompts = [self.prompts[i] for i in self.data.prompt_index[index].tolist()]
        return batch_sequences(prompts, tokens, self.model.config.pad_token_id)

    def _bins(self, logits: torch.Tensor) -> torch.Tensor:
        return logits[..., self.lowest_id : self.highest_id + 1]

    @torch.no_grad()
    def _teacher_answers(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The teacher's greedy action tokens [M, 7], their bin log-probabilities [M, 7, bins] (fp16) and its patch
        tokens [M, N, D] (fp16) on every clean frame, and the patch tokens' variance; reread from OUT/teacher.pt
        when it holds these frames' and this teacher's."""
        path = self.out / TEACHER_FILE
        key = {"digest": self.data.digest, "teacher": self.config.align_to}
        if path.is_file():
            cached = torch.load(path, map_location="cpu", weights_only=True)
            if cached["key"] == key:
                return cached["tokens"], cached["logp"], cached["patches"], cached["scale"]
        model, rows = self.teacher.model.eval(), len(self.data)
        tokens = torch.zeros(rows, ACTION_DIM, dtype=torch.long)
        logp = torch.empty(rows, ACTION_DIM, self.highest_id - self.lowest_id + 1, dtype=torch.float16)
        patches = None
        for done, chunk in enumerate(torch.arange(rows).split(TEACHER_CHUNK)):
            mine = patch_tokens(model, self.pixels(self.data.frames[chunk], augment=False))
            if patches is None:
                patches = torch.empty(rows, *mine.shape[1:], dtype=torch.float16)
            greedy = torch.full((len(chunk), ACTION_DIM), self.lowest_id, dtype=torch.long)
            for k in range(ACTION_DIM):  # token k depends on the tokens before it: greedy decoding, teacher-forced
                logits = self._bins(action_logits_of_patches(model, mine, *self._rows(chunk, greedy)))
                greedy[:, k] = logits[:, k].argmax(-1) + self.lowest_id
            tokens[chunk], patches[chunk] = greedy, mine.half()
            logp[chunk] = F.log_softmax(logits, -1).half()  # the last pass was forced with every greedy token
            if (done + 1) % 20 == 0 or chunk[-1] == rows - 1:
                print(f"teacher: {int(chunk[-1]) + 1}/{rows} frames answered", file=self.stream, flush=True)
        scale = patches[self.train_index[:SCALE_ROWS]].float().var(dim=(0, 1)).mean()
        self.out.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        torch.save({"key": key, "tokens": tokens, "logp": logp, "patches": patches, "scale": scale}, partial)
        partial.replace(path)
        return tokens, logp, patches, scale
