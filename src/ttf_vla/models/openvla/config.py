"""OpenVLA architecture settings, read from and written to the checkpoint's `config.json`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .llama import LlamaConfig

DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"

# Fields of HF's LlamaConfig that the real config.json leaves out take HF's defaults, exactly as the
# official remote code builds its language model (e.g. rms_norm_eps 1e-6, not Llama-2's 1e-5).
HF_LLAMA_DEFAULTS = dict(
    vocab_size=32000,
    hidden_size=4096,
    intermediate_size=11008,
    num_hidden_layers=32,
    num_attention_heads=32,
    num_key_value_heads=None,
    rms_norm_eps=1e-6,
    rope_theta=10000.0,
    max_position_embeddings=2048,
)

# Our own keys in config.json: timm keyword overrides per tower, for the small models we build, and the
# decoder layer that TTF settings read on a model whose depth is not the 7B model's 32 layers.
TOWER_OVERRIDES_KEY = "ttf_vla_timm_overrides"
ATTENTION_LAYER_KEY = "ttf_vla_attention_layer"
REUSE_LAYERS_KEY = "ttf_vla_reuse_layers"


@dataclass
class OpenVLAConfig:
    """The fused DINOv2 + SigLIP backbone, the 3-layer projector, and the Llama decoder."""

    timm_model_ids: tuple[str, str] = (DINO_ID, SIGLIP_ID)
    image_size: int = 224
    tower_overrides: tuple[dict, dict] = ({}, {})
    text: LlamaConfig = field(default_factory=lambda: text_config_from_hf({"vocab_size": 32064}))
    n_action_bins: int = 256
    pad_token_id: int = 32000
    norm_stats: dict = field(default_factory=dict)
    # Where TTF reads attention when a setting does not say (None: the presets' layer 15, the 7B model's).
    ttf_attention_layer: int | None = None
    # Where VLA-Cache drops reusable tokens when a setting does not say (None: its layers 2/6/9/11 of 32).
    vla_cache_reuse_layers: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if len(self.timm_model_ids) != 2:
            raise ValueError(
                f"only the fused two-tower backbone (DINOv2 + SigLIP) is supported, got timm ids {self.timm_model_ids}"
            )
        if self.image_size % 14:
            raise ValueError(f"image_size must be a multiple of the 14-pixel patch, got {self.image_size}")
        if self.n_action_bins < 2 or self.n_action_bins > self.text.vocab_size:
            raise ValueError(f"n_action_bins={self.n_action_bins} does not fit vocab {self.text.vocab_size}")
        layer = self.ttf_attention_layer
        if layer is not None and not 0 <= layer < self.text.num_hidden_layers:
            raise ValueError(f"{ATTENTION_LAYER_KEY}={layer} is not a layer of this {self.text.num_hidden_layers}-layer decoder")
        layers = self.vla_cache_reuse_layers
        if layers is not None:
            self.vla_cache_reuse_layers = layers = tuple(int(v) for v in layers)
            if not layers or any(not 0 <= v < self.text.num_hidden_layers for v in layers) or list(layers) != sorted(set(layers)):
                raise ValueError(f"{REUSE_LAYERS_KEY}={list(layers)} is not an increasing list of layers of this "
                                 f"{self.text.num_hidden_layers}-layer decoder")

    @property
    def num_patches(self) -> int:
        return (self.image_size // 14) ** 2

    @classmethod
    def from_hf_dict(cls, d: dict) -> "OpenVLAConfig":
        """Build from a real OpenVLA `config.json` (or one we wrote)."""
        if d.get("use_fused_vision_backbone") is False:
            raise ValueError("this checkpoint uses a single vision tower; only the fused DINOv2 + SigLIP backbone is supported")
        ids = tuple(d.get("timm_model_ids") or (DINO_ID, SIGLIP_ID))
        sizes = d.get("image_sizes") or [224, 224]
        if len(set(sizes)) != 1:
            raise ValueError(f"towers with different image sizes are not supported: {sizes}")
        overrides = d.get(TOWER_OVERRIDES_KEY) or [{}, {}]
        return cls(
            timm_model_ids=ids,
            image_size=int(sizes[0]),
            tower_overrides=(dict(overrides[0]), dict(overrides[1])),
            text=text_config_from_hf(d.get("text_config") or {}),
            n_action_bins=int(d.get("n_action_bins", 256)),
            pad_token_id=int(d.get("pad_token_id", 32000)),
            norm_stats=d.get("norm_stats") or {},
            ttf_attention_layer=d.get(ATTENTION_LAYER_KEY),
            vla_cache_reuse_layers=d.get(REUSE_LAYERS_KEY),
        )

    def to_hf_dict(self) -> dict:
        d = {
            "architectures": ["OpenVLAForActionPrediction"],
            "model_type": "openvla",
            "arch_specifier": "no-align+fused-gelu-mlp",
            "vision_backbone_id": "dinosiglip-vit-so-224px",
            "llm_backbone_id": "llama2-7b-pure",
            "use_fused_vision_backbone": True,
            "timm_model_ids": list(self.timm_model_ids),
            "timm_override_act_layers": [None, None],
            "image_sizes": [self.image_size, self.image_size],
            "image_resize_strategy": "resize-naive",
            "n_action_bins": self.n_action_bins,
            "pad_token_id": self.pad_token_id,
            "pad_to_multiple_of": 64,
            "text_config": {"model_type": "llama", **self.text.to_dict()},
            "norm_stats": self.norm_stats,
            "torch_dtype": "bfloat16",
        }
        if any(self.tower_overrides):
            d[TOWER_OVERRIDES_KEY] = [dict(o) for o in self.tower_overrides]
        if self.ttf_attention_layer is not None:
            d[ATTENTION_LAYER_KEY] = self.ttf_attention_layer
        if self.vla_cache_reuse_layers is not None:
            d[REUSE_LAYERS_KEY] = list(self.vla_cache_reuse_layers)
        return d

    def replace(self, **changes) -> "OpenVLAConfig":
        return dataclasses.replace(self, **changes)


def text_config_from_hf(text_config: dict) -> LlamaConfig:
    """HF's LlamaConfig defaults under the fields the checkpoint states."""
    defaults = {k: v for k, v in HF_LLAMA_DEFAULTS.items() if v is not None}
    return LlamaConfig.from_dict({**defaults, **text_config})
