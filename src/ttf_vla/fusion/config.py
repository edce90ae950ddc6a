"""TTF configuration: one validated dataclass and its named presets (labels are read by `ttf_vla.settings`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

MODES = ("hybrid", "pixel", "attention")
ATTENTION_SOURCES = ("text", "action")
PIXEL_SPACES = ("normalized", "rgb")
REFRESH = ("keyframe", "rolling")
PIXEL_FLOORS = ("none", "median")
TOPK_SCOPES = ("camera", "joint")


@dataclass(frozen=True)
class TTFConfig:
    """Temporal Token Fusion settings.

    mode: which detectors mark a patch for recomputation. ``hybrid`` = pixel OR attention (the paper's
        method), ``pixel`` and ``attention`` are the ablations of the paper's Table 4.
    keyframe: K. Every K-th policy query of an episode (step 0, K, 2K, ...) recomputes every patch.
    refresh: how staleness is bounded. ``keyframe`` = the paper: every K-th step recomputes everything.
        ``rolling``: only step 0 is a keyframe; at every later step t the patches with index % K == t % K
        are recomputed besides those the detectors pick. Either way no patch is reused for more than K - 1
        steps in a row, but a rolling refresh spreads the cost evenly (no step pays the full price).
    topk: k. The k patches with the highest attention relevance are always recomputed.
    topk_scope: with several cameras (OpenVLA-OFT: third-person and wrist), ``camera`` = the k most relevant
        patches of each camera's N; ``joint`` = the k x cameras most relevant of all cameras' patches together,
        so the camera the prompt attends to more gets more of them. One camera: the same.
    cameras: with several cameras, which ones TTF fuses: ``all``, or camera names joined by ``/`` (OpenVLA-OFT:
        ``primary``, ``wrist``); the others are recomputed at every step. One camera: ``all``.
    tau: pixel threshold; a patch changed when its mean |delta gray| is strictly greater than tau. Units
        follow ``pixel_space``: with ``normalized`` tau is in units of each tower's normalised input
        (SigLIP: (x - 0.5) / 0.5, so tau 0.03 = 0.015 in [0, 1] pixel units; DINO: ImageNet std ~0.226, so
        tau 0.03 = ~0.0068), with ``rgb`` tau is in [0, 1] pixel units.
    attention_source: ``text`` averages the rows of every prompt position after the vision tokens;
        ``action`` uses the single row of the last prefill position, the query whose output is the first
        action token (the reference's action mode reads a row beyond the sequence and is broken).
    attention_layer: 0-based decoder layer whose prefill attention probabilities are read.
    max_text_rows: cap on the text rows averaged (the reference reads at most 35); None = all.
    pixel_floor: ``none`` = the paper: a patch changed when its difference exceeds tau. ``median``: when it
        exceeds tau plus the frame's median patch difference, a noise floor (sensor noise moves every patch;
        the `noise-aware` preset).
    pixel_space: ``normalized`` = the reference: one mask per vision tower, computed on that tower's
        normalised model input; ``rgb`` = the paper's equations literally: one mask per patch on the
        [0, 1] RGB image, shared by all towers.
    num_patches: N, patches per image (16 x 16 = 256 for 224 px and 14 px patches).
    patch_size: pixels per patch side for the pixel detector.
    """

    mode: str = "hybrid"
    keyframe: int = 3
    refresh: str = "keyframe"
    topk: int = 70
    topk_scope: str = "camera"
    cameras: str = "all"
    tau: float = 0.03
    pixel_floor: str = "none"
    attention_source: str = "text"
    attention_layer: int = 15
    max_text_rows: int | None = 35
    pixel_space: str = "normalized"
    num_patches: int = 256
    patch_size: int = 14

    def __post_init__(self) -> None:
        def fail(message: str) -> None:
            raise ValueError(f"invalid TTF config: {message}")

        if self.mode not in MODES:
            fail(f"mode {self.mode!r} is unknown; accepted: {', '.join(MODES)}")
        if self.attention_source not in ATTENTION_SOURCES:
            fail(f"attention_source {self.attention_source!r} is unknown; accepted: {', '.join(ATTENTION_SOURCES)}")
        if self.refresh not in REFRESH:
            fail(f"refresh {self.refresh!r} is unknown; accepted: {', '.join(REFRESH)}")
        if self.pixel_floor not in PIXEL_FLOORS:
            fail(f"pixel_floor {self.pixel_floor!r} is unknown; accepted: {', '.join(PIXEL_FLOORS)}")
        if self.pixel_space not in PIXEL_SPACES:
            fail(f"pixel_space {self.pixel_space!r} is unknown; accepted: {', '.join(PIXEL_SPACES)}")
        if self.topk_scope not in TOPK_SCOPES:
            fail(f"topk_scope {self.topk_scope!r} is unknown; accepted: {', '.join(TOPK_SCOPES)}")
        if not isinstance(self.cameras, str) or not all(name.strip() for name in self.cameras.split("/")):
            fail(f"cameras must be 'all' or camera names joined by '/' (e.g. primary), got {self.cameras!r}")
        if not is_int(self.keyframe) or self.keyframe < 1:
            fail(f"keyframe (K) must be an integer >= 1, got {self.keyframe!r}")
        if not is_int(self.num_patches) or self.num_patches < 1:
            fail(f"num_patches must be an integer >= 1, got {self.num_patches!r}")
        if not is_int(self.topk) or not 0 <= self.topk <= self.num_patches:
            fail(f"topk (k) must be an integer in [0, num_patches={self.num_patches}], got {self.topk!r}")
        if isinstance(self.tau, bool) or not isinstance(self.tau, (int, float)) or not self.tau >= 0:
            fail(f"tau must be a number >= 0, got {self.tau!r}")
        if not is_int(self.attention_layer) or self.attention_layer < 0:
            fail(f"attention_layer must be an integer >= 0, got {self.attention_layer!r}")
        if self.max_text_rows is not None and (not is_int(self.max_text_rows) or self.max_text_rows < 1):
            fail(f"max_text_rows must be None or an integer >= 1, got {self.max_text_rows!r}")
        if not is_int(self.patch_size) or self.patch_size < 1:
            fail(f"patch_size must be an integer >= 1, got {self.patch_size!r}")

    @property
    def fused_cameras(self) -> tuple[str, ...] | None:
        """The cameras TTF fuses, or None for all."""
        return None if self.cameras == "all" else tuple(name.strip() for name in self.cameras.split("/"))

    @property
    def uses_pixels(self) -> bool:
        return self.mode in ("hybrid", "pixel")

    @property
    def uses_attention(self) -> bool:
        return self.mode in ("hybrid", "attention")

    def replace(self, **changes) -> "TTFConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for key, default in (("topk_scope", "camera"), ("cameras", "all")):
            if d[key] == default:  # the defaults (and the only meaning with one camera): lines stay as before them
                del d[key]
        return d


def is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_LIBERO = TTFConfig()

PRESETS: dict[str, TTFConfig] = {
    # The paper's LIBERO / SimplerEnv setting, with the reference's per-tower masks.
    "libero": _LIBERO,
    # The paper's Franka setting.
    "real-robot": _LIBERO.replace(tau=0.01, topk=100),
    "pixel-only": _LIBERO.replace(mode="pixel"),
    "attention-only": _LIBERO.replace(mode="attention"),
    # The paper's equations read literally: one mask per patch on the [0, 1] RGB image.
    "paper-literal": _LIBERO.replace(pixel_space="rgb"),
    # Ours, for noisy cameras: tau above each frame's median patch change (docs/robustness.md).
    "noise-aware": _LIBERO.replace(pixel_floor="median"),
}


def preset(name: str) -> TTFConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown TTF preset {name!r}; accepted: {', '.join(PRESETS)}") from None
