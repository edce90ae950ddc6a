"""pi0's architecture and inputs, read from LeRobot's `config.json` (``"type": "pi0"`` or ``"pi05"``, SPEC section 15).

LeRobot's file names the two Gemma variants (``gemma_2b``, ``gemma_300m``), the chunk, the padded state/action
sizes, the denoising steps, the prompt length and the cameras (`input_features` of type VISUAL, plus
`empty_cameras` slots it adds itself); the sizes behind the variant names are fixed in its code and ours. Our
small models state their sizes under `SIZES_KEY`, a key LeRobot does not write.

pi0.5 (``"type": "pi05"``, LeRobot's PI05Config) has the same fields but its own defaults: the prompt up to 200
tokens (it carries the discretised state) and QUANTILES statistics for state and action.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from ..openvla.checkpoint import CheckpointError

TYPE = "pi0"
TYPE_PI05 = "pi05"
TYPES = (TYPE, TYPE_PI05)
SIZES_KEY = "ttf_vla_pi0_sizes"  # ours: the sizes of a small model (a real checkpoint names variants)
IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
PALIGEMMA_VOCAB = 257152
DTYPES = ("bfloat16", "float32")
NORM_MODES = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}  # LeRobot's pi0 defaults
NORM_MODES_PI05 = {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}  # PI05Config's


def _fail(message: str):
    raise CheckpointError(f"pi0 config: {message}")


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


@dataclass(frozen=True)
class GemmaSize:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if not _positive_int(value):
                raise CheckpointError(f"pi0 Gemma size {name} must be a positive integer, got {value!r}")
        if self.num_heads % self.num_kv_heads:
            raise CheckpointError(f"pi0 Gemma num_heads {self.num_heads} is not a multiple of num_kv_heads {self.num_kv_heads}")
        if self.head_dim % 2:
            raise CheckpointError(f"pi0 Gemma head_dim {self.head_dim} must be even (rotary embeddings)")


@dataclass(frozen=True)
class VisionSize:
    """SigLIP (So400m/14 in pi0): width, depth, heads, MLP, patch."""

    width: int = 1152
    depth: int = 27
    num_heads: int = 16
    mlp_dim: int = 4304
    patch_size: int = 14

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if not _positive_int(value):
                raise CheckpointError(f"pi0 SigLIP size {name} must be a positive integer, got {value!r}")
        if self.width % self.num_heads:
            raise CheckpointError(f"pi0 SigLIP width {self.width} is not a multiple of its {self.num_heads} heads")


# openpi's and LeRobot's `get_gemma_config`.
VARIANTS = {
    "gemma_2b": GemmaSize(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaSize(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
}


@dataclass(frozen=True)
class Pi0Config:
    paligemma: GemmaSize = VARIANTS["gemma_2b"]
    expert: GemmaSize = VARIANTS["gemma_300m"]
    vision: VisionSize = VisionSize()
    vocab_size: int = PALIGEMMA_VOCAB
    image_size: int = 224
    image_keys: tuple[str, ...] = (IMAGE_PREFIX + "image", IMAGE_PREFIX + "image2", IMAGE_PREFIX + "empty_camera_0")
    state_dim: int = 8  # the dataset's, before padding to max_state_dim
    action_dim: int = 7
    chunk_size: int = 50
    n_action_steps: int = 50
    max_state_dim: int = 32
    max_action_dim: int = 32
    num_inference_steps: int = 10
    min_period: float = 4e-3
    max_period: float = 4.0
    tokenizer_max_length: int = 48
    paligemma_variant: str | None = "gemma_2b"  # None: a small model of our own sizes
    action_expert_variant: str | None = "gemma_300m"
    rms_norm_eps: float = 1e-6
    layer_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    pi05: bool = False  # pi0.5: adaptive norms in the expert, the state in the prompt, quantile statistics
    raw: dict = field(default_factory=dict, compare=False, repr=False)  # the file as read, written back unchanged

    def __post_init__(self) -> None:
        fail = _fail
        for name in ("vocab_size", "image_size", "state_dim", "action_dim", "chunk_size", "n_action_steps",
                     "max_state_dim", "max_action_dim", "num_inference_steps", "tokenizer_max_length"):
            if not _positive_int(getattr(self, name)):
                fail(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.paligemma.depth != self.expert.depth:
            fail(f"the action expert has {self.expert.depth} layers, PaliGemma's Gemma {self.paligemma.depth}: pi0 "
                 f"runs them layer by layer together, so they must match")
        if (self.paligemma.num_heads, self.paligemma.num_kv_heads, self.paligemma.head_dim) != (
                self.expert.num_heads, self.expert.num_kv_heads, self.expert.head_dim):
            fail("the action expert's heads (num_heads, num_kv_heads, head_dim) must equal PaliGemma's: one attention "
                 "runs over both experts' tokens")
        if self.image_size % self.vision.patch_size:
            fail(f"image_resolution {self.image_size} is not a whole number of {self.vision.patch_size}-pixel patches")
        if self.n_action_steps > self.chunk_size:
            fail(f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})")
        if self.state_dim > self.max_state_dim or self.action_dim > self.max_action_dim:
            fail(f"state {self.state_dim} / action {self.action_dim} dims exceed max_state_dim {self.max_state_dim} / "
                 f"max_action_dim {self.max_action_dim}")
        if self.expert.width % 2:
            fail(f"the action expert's width {self.expert.width} must be even: the time embedding is half sines, "
                 f"half cosines")
        if not self.image_keys or len(set(self.image_keys)) != len(self.image_keys):
            fail(f"input_features must name distinct cameras (type VISUAL), got {list(self.image_keys)}")

    @property
    def type(self) -> str:
        return TYPE_PI05 if self.pi05 else TYPE

    @property
    def norm_modes(self) -> dict[str, str]:
        return dict(NORM_MODES_PI05 if self.pi05 else NORM_MODES)

    @property
    def num_layers(self) -> int:
        return self.paligemma.depth

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.vision.patch_size) ** 2

    @property
    def prefix_length(self) -> int:
        return len(self.image_keys) * self.num_patches + self.tokenizer_max_length

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Pi0Config":
        """LeRobot's config.json -> Pi0Config; a clear error for another policy type or a misshaped field."""
        if not isinstance(d, Mapping):
            _fail(f"config.json must hold a JSON object, got {type(d).__name__}")
        if d.get("type") not in TYPES:
            _fail(f"config.json has type {d.get('type')!r}; this loader reads LeRobot's {' and '.join(map(repr, TYPES))} "
                  f"policies only")
        pi05 = d["type"] == TYPE_PI05
        modes = NORM_MODES_PI05 if pi05 else NORM_MODES
        if d.get("dtype", "float32") not in DTYPES:  # LeRobot's PI0Config/PI05Config refuse the rest too
            _fail(f"dtype {d.get('dtype')!r} is unknown; accepted: {', '.join(DTYPES)}")
        rtc = d.get("rtc_config")
        if rtc is not None and (not isinstance(rtc, Mapping) or rtc.get("enabled", False)):
            _fail(f"rtc_config {rtc!r}: real-time chunking (denoising guided by the previous chunk) is not implemented "
                  f"here; accepted: null or enabled false")
        sizes = d.get(SIZES_KEY)
        # LeRobot's loader checks the names whatever the sizes; so do we.
        paligemma = _variant(d, "paligemma_variant", "gemma_2b")
        expert = _variant(d, "action_expert_variant", "gemma_300m")
        if sizes is None:
            vision, vocab = VisionSize(), PALIGEMMA_VOCAB
            names = (d.get("paligemma_variant", "gemma_2b"), d.get("action_expert_variant", "gemma_300m"))
        else:
            if not isinstance(sizes, Mapping) or set(sizes) != {"paligemma", "expert", "vision", "vocab_size"}:
                _fail(f"{SIZES_KEY} must map paligemma, expert, vision and vocab_size, got {sizes!r}")
            paligemma, expert = (_sizes(GemmaSize, sizes[k], k) for k in ("paligemma", "expert"))
            vision, vocab, names = _sizes(VisionSize, sizes["vision"], "vision"), sizes["vocab_size"], (None, None)
        resolution = d.get("image_resolution", [224, 224])
        if not (isinstance(resolution, (list, tuple)) and len(resolution) == 2 and resolution[0] == resolution[1]
                and _positive_int(resolution[0])):
            _fail(f"image_resolution must be a square [size, size], got {resolution!r}")
        mapping = d.get("normalization_mapping", modes)
        for kind in ("STATE", "ACTION"):
            mode = mapping.get(kind, modes[kind]) if isinstance(mapping, Mapping) else None
            if mode != modes[kind]:
                _fail(f"normalization_mapping {kind} is {mode!r}; {d['type']} here reads {modes[kind]} statistics "
                      f"(LeRobot's {d['type']} default)")
        inputs, outputs = _features(d, "input_features"), _features(d, "output_features")
        image_keys = [k for k, f in inputs.items() if f["type"] == "VISUAL"]
        empty = d.get("empty_cameras", 0)
        if not isinstance(empty, int) or empty < 0:
            _fail(f"empty_cameras must be an integer >= 0, got {empty!r}")
        # LeRobot's validate_features adds these slots (always masked); a saved file may list them already.
        image_keys += [k for k in (f"{IMAGE_PREFIX}empty_camera_{i}" for i in range(empty)) if k not in image_keys]
        max_state, max_action = d.get("max_state_dim", 32), d.get("max_action_dim", 32)
        return cls(
            paligemma=paligemma, expert=expert, vision=vision, vocab_size=vocab, image_size=resolution[0],
            image_keys=tuple(image_keys),
            state_dim=_vector_dim(inputs, STATE_KEY, "STATE", max_state),
            action_dim=_vector_dim(outputs, ACTION_KEY, "ACTION", max_action),
            chunk_size=d.get("chunk_size", 50), n_action_steps=d.get("n_action_steps", 50),
            max_state_dim=max_state, max_action_dim=max_action,
            num_inference_steps=d.get("num_inference_steps", 10),
            min_period=float(d.get("min_period", 4e-3)), max_period=float(d.get("max_period", 4.0)),
            tokenizer_max_length=d.get("tokenizer_max_length", 200 if pi05 else 48),
            paligemma_variant=names[0], action_expert_variant=names[1], pi05=pi05, raw=dict(d),
        )

    def to_dict(self) -> dict:
        """LeRobot's fields (what `from_dict` reads); a loaded file's other keys and its feature shapes (the
        dataset's image size) are kept as they were."""
        feature = lambda kind, n: {"type": kind, "shape": [n]}  # noqa: E731
        inputs = {k: {"type": "VISUAL", "shape": [3, self.image_size, self.image_size]}
                  for k in self.image_keys if not k.startswith(IMAGE_PREFIX + "empty_camera_")}
        inputs[STATE_KEY] = feature("STATE", self.state_dim)
        d = dict(
            type=self.type, chunk_size=self.chunk_size, n_action_steps=self.n_action_steps, max_state_dim=self.max_state_dim,
            max_action_dim=self.max_action_dim, num_inference_steps=self.num_inference_steps, min_period=self.min_period,
            max_period=self.max_period, image_resolution=[self.image_size, self.image_size],
            tokenizer_max_length=self.tokenizer_max_length, normalization_mapping=self.norm_modes,
            input_features=self.raw.get("input_features", inputs),
            output_features=self.raw.get("output_features", {ACTION_KEY: feature("ACTION", self.action_dim)}),
            empty_cameras=self.raw.get("empty_cameras", sum(k.startswith(IMAGE_PREFIX + "empty_camera_") for k in self.image_keys)),
        )
        if self.paligemma_variant is None:
            d[SIZES_KEY] = {"paligemma": dataclasses.asdict(self.paligemma), "expert": dataclasses.asdict(self.expert),
                            "vision": dataclasses.asdict(self.vision), "vocab_size": self.vocab_size}
            d.update(paligemma_variant="gemma_2b", action_expert_variant="gemma_300m")  # LeRobot's loader insists
        else:
            d.update(paligemma_variant=self.paligemma_variant, action_expert_variant=self.action_expert_variant)
        return {**d, **{k: v for k, v in self.raw.items() if k not in d and k != SIZES_KEY}}

    def replace(self, **changes) -> "Pi0Config":
        return dataclasses.replace(self, **changes)


def _variant(d: Mapping, key: str, default: str) -> GemmaSize:
    name = d.get(key, default)
    if name not in VARIANTS:
        _fail(f"{key} {name!r} is unknown; accepted: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def _sizes(kind, given, what: str):
    names = {f.name for f in dataclasses.fields(kind)}
    if not isinstance(given, Mapping) or not set(given) <= names:
        _fail(f"{SIZES_KEY}.{what} must map some of {', '.join(sorted(names))}, got {given!r}")
    return kind(**given)


def _features(d: Mapping, key: str) -> dict:
    features = d.get(key, {})
    if not isinstance(features, Mapping):
        _fail(f"{key} must map feature names to {{type, shape}}, got {features!r}")
    for name, feature in features.items():
        if (not isinstance(feature, Mapping) or not isinstance(feature.get("type"), str)
                or not isinstance(feature.get("shape"), (list, tuple))
                or not all(_positive_int(n) for n in feature["shape"])):
            _fail(f"{key}[{name!r}] must be {{\"type\": ..., \"shape\": [positive ints]}}, got {feature!r}")
        if feature["type"] == "VISUAL" and (len(feature["shape"]) != 3 or feature["shape"][0] != 3):
            _fail(f"{key}[{name!r}] is VISUAL, so its shape must be [3, H, W], got {list(feature['shape'])}")
    return dict(features)


def _vector_dim(features: Mapping, key: str, kind: str, default: int) -> int:
    """The dim of the state or action feature; LeRobot adds one of the padded size when none is listed."""
    if key not in features:
        return default
    feature = features[key]
    if feature["type"] != kind or len(feature["shape"]) != 1:
        _fail(f"{key} must be a {kind} feature of shape [n], got {dict(feature)}")
    return feature["shape"][0]
