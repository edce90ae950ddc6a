"""The configs of the inference settings beyond plain TTF: VLA-Cache, TTF on VLA-Cache, and direct K/V reuse
(ttf-kqv). What a whole setting is (`InferenceSetting`) and its label grammar live in `ttf_vla.settings`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..fusion.config import PRESETS, TTFConfig, is_int

# The settings beyond plain TTF, by the names their labels start with (`InferenceSetting.kind`).
VLA_CACHE, VLA_CACHE_TTF, TTF_KQV = "vla-cache", "vla-cache+ttf", "ttf-kqv"
SETTING_NAMES = (VLA_CACHE, VLA_CACHE_TTF, TTF_KQV)

FUSION_LIMITS = ("target", "cap")
FUSION_RANKS = ("importance", "similarity")


@dataclass(frozen=True)
class VLACacheConfig:
    """VLA-Cache (Xu et al. 2025) and, for `vla-cache+ttf`, how TTF picks its fused patches.

    static_threshold: a patch is static when the cosine similarity of its raw 14x14x3 uint8 block
        between the current and the previous frame is >= this.
    static_topk: at most this many static patches, the most similar first.
    evict_topk: task-relevant eviction: the previous step's `evict_topk` most important patches
        (text-to-vision attention of `attention_layer`) are never reused.
    attention_layer: decoder layer whose prefill attention gives the importance scores.
    max_text_rows: importance = mean over the prompt rows after the vision tokens, at most this many
        (35, as VLA-Cache's and TTF's reference code); None = all.
    reuse_layers: decoder layers at which reusable positions are dropped from the prefill (layers
        before the first one always recompute everything).
    growth_factor: damping of increases in the entropy-based layer schedule.
    entropy_every: the schedule's per-layer attention entropies are measured every this many steps (1 =
        VLA-Cache: every step, an fp32 side computation over every layer's attention map); a larger value
        reuses the last measured schedule in between, a named approximation that saves that computation.
    fused_share: vla-cache+ttf only: the share of the patches fused (previous token kept) at each
        non-keyframe step, a target set in advance (the paper's task-adaptive "fusion rates": 0.3 for
        LIBERO Object/Spatial/Long, 0.5 for Goal); the fusion rate is what a run then measures.
    fusion_limit: ``target`` = exactly round(fused_share * N) patches are fused, chosen among all patches;
        ``cap`` = only VLA-Cache's reusable patches (static, not task-relevant) may be fused, at most
        round(fused_share * N) of them.
    fusion_rank: which candidates are fused first: ``importance`` (lowest importance first) or
        ``similarity`` (highest raw-patch cosine similarity first).
    """

    static_threshold: float = 0.996
    static_topk: int = 130
    evict_topk: int = 120
    attention_layer: int = 15
    max_text_rows: int | None = 35
    reuse_layers: tuple[int, ...] = (2, 6, 9, 11)
    growth_factor: float = 0.55
    entropy_every: int = 1
    patch_size: int = 14
    num_patches: int = 256
    fused_share: float = 0.3
    fusion_limit: str = "target"
    fusion_rank: str = "importance"

    def __post_init__(self) -> None:
        def fail(message: str) -> None:
            raise ValueError(f"invalid VLA-Cache config: {message}")

        if not _is_number(self.static_threshold) or not -1.0 <= self.static_threshold <= 1.0:
            fail(f"static_threshold must be a cosine similarity in [-1, 1], got {self.static_threshold!r}")
        if not is_int(self.num_patches) or self.num_patches < 1:
            fail(f"num_patches must be an integer >= 1, got {self.num_patches!r}")
        for name in ("static_topk", "evict_topk"):
            value = getattr(self, name)
            if not is_int(value) or not 0 <= value <= self.num_patches:
                fail(f"{name} must be an integer in [0, num_patches={self.num_patches}], got {value!r}")
        if not is_int(self.attention_layer) or self.attention_layer < 0:
            fail(f"attention_layer must be an integer >= 0, got {self.attention_layer!r}")
        if self.max_text_rows is not None and (not is_int(self.max_text_rows) or self.max_text_rows < 1):
            fail(f"max_text_rows must be None or an integer >= 1, got {self.max_text_rows!r}")
        layers = self.reuse_layers
        if (
            not isinstance(layers, tuple)
            or not layers
            or not all(is_int(layer) and layer >= 0 for layer in layers)
            or any(b <= a for a, b in zip(layers, layers[1:]))
        ):
            fail(f"reuse_layers must be a non-empty, strictly increasing tuple of layer indices >= 0, got {layers!r}")
        if not _is_number(self.growth_factor) or not 0.0 <= self.growth_factor <= 1.0:
            fail(f"growth_factor must be a number in [0, 1], got {self.growth_factor!r}")
        if not is_int(self.patch_size) or self.patch_size < 1:
            fail(f"patch_size must be an integer >= 1, got {self.patch_size!r}")
        if not is_int(self.entropy_every) or self.entropy_every < 1:
            fail(f"entropy_every must be an integer >= 1, got {self.entropy_every!r}")
        if not _is_number(self.fused_share) or not 0.0 <= self.fused_share <= 1.0:
            fail(f"fused_share must be a number in [0, 1], got {self.fused_share!r}")
        if self.fusion_limit not in FUSION_LIMITS:
            fail(f"fusion_limit {self.fusion_limit!r} is unknown; accepted: {', '.join(FUSION_LIMITS)}")
        if self.fusion_rank not in FUSION_RANKS:
            fail(f"fusion_rank {self.fusion_rank!r} is unknown; accepted: {', '.join(FUSION_RANKS)}")

    @property
    def fused_per_step(self) -> int:
        """Patches fused at a non-keyframe step under `target` (at most this many under `cap`)."""
        return round(self.fused_share * self.num_patches)

    def replace(self, **changes) -> "VLACacheConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["reuse_layers"] = list(self.reuse_layers)
        return d


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def importance_ttf_config(vla_cache: VLACacheConfig, keyframe: int = 3, refresh: str = "keyframe") -> TTFConfig:
    """The TTF config of `vla-cache+ttf`: keyframes every `keyframe` steps (or a rolling refresh), attention from the same layer
    and rows as VLA-Cache's importance. With the default `target` + `importance` fusion this is exactly
    TTF's attention-only mode with k = N - round(rate * N)."""
    return PRESETS["attention-only"].replace(
        keyframe=keyframe,
        refresh=refresh,
        topk=vla_cache.num_patches - vla_cache.fused_per_step,
        attention_layer=vla_cache.attention_layer,
        max_text_rows=vla_cache.max_text_rows,
        num_patches=vla_cache.num_patches,
        patch_size=vla_cache.patch_size,
    )
