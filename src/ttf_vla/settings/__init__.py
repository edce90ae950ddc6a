"""What a `--ttf` label means: the one grammar for every inference setting and its overrides.

    off                                 plain OpenVLA
    <TTF preset>[:key=value,...]        TTF (presets: ttf_vla.fusion.PRESETS), e.g. libero:K=5,k=100
    vla-cache[:key=value,...]           VLA-Cache, no token fusion
    vla-cache+ttf[:key=value,...]       TTF whose mask comes from VLA-Cache's importance scores
    ttf-kqv[:key=value,...]             the `libero` preset + direct K/V reuse of the fused tokens

A list (`off,libero,libero:K=5,topk=100`) is split at commas; a bare `key=value` item continues the
overrides of the label before it. Values are typed like the field they set; booleans take 1/0,
true/false, yes/no or on/off. This module owns what a setting is: `InferenceSetting`, the label grammar and
the checkpoint's defaults, applied to the parsed object. Its parts are validated dataclasses of their own
(`ttf_vla.fusion`'s TTFConfig and presets, `ttf_vla.reuse`'s VLACacheConfig).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..fusion.config import PRESETS, TTFConfig
from .labels import split_label_list, split_overrides
from ..reuse.config import SETTING_NAMES, TTF_KQV, VLA_CACHE, VLA_CACHE_TTF, VLACacheConfig, importance_ttf_config

OFF = "off"


@dataclass(frozen=True)
class InferenceSetting:
    """What one `--ttf` label means.

    ttf: TTF config, or None (no token fusion).
    vla_cache: VLA-Cache config, or None. With `ttf` as well, TTF's fused patches are chosen from
        VLA-Cache's importance scores (`vla-cache+ttf`).
    kv_reuse: ttf-kqv: on non-keyframe steps, the positions whose token TTF fused in both towers are
        not recomputed in the decoder; their K/V at every layer come from the previous step's cache.
    reuse_towers: ttf-kqv only: the same inside each vision tower, per tower.
    label: the label it was parsed from (informational).
    explicit: the fields its label named itself (`settings.parse_setting` records them), so that a checkpoint's
        defaults fill in only the others; None for a setting built by hand, which is taken as it is.
    """

    ttf: TTFConfig | None = None
    vla_cache: VLACacheConfig | None = None
    kv_reuse: bool = False
    reuse_towers: bool = False
    label: str | None = field(default=None, compare=False)
    explicit: frozenset[str] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        def fail(message: str) -> None:
            raise ValueError(f"invalid inference setting: {message}")

        if self.kv_reuse and self.ttf is None:
            fail("kv_reuse (ttf-kqv) reuses the K/V of the tokens TTF fuses, so it needs a TTF config")
        if self.kv_reuse and self.vla_cache is not None:
            fail("kv_reuse (ttf-kqv) and VLA-Cache are separate settings; pick one")
        if self.reuse_towers and not self.kv_reuse:
            fail("reuse_towers needs kv_reuse (ttf-kqv)")
        if self.vla_cache is not None and self.ttf is not None:
            expected = importance_ttf_config(self.vla_cache, self.ttf.keyframe, self.ttf.refresh)
            if self.ttf != expected:
                fail(
                    "with VLA-Cache, TTF's fusion follows VLA-Cache's importance scores: build the TTF config with "
                    "importance_ttf_config(vla_cache, keyframe, refresh) (set the fused share with fused_share, not topk)"
                )

    @property
    def kind(self) -> str:
        if self.vla_cache is not None:
            return VLA_CACHE_TTF if self.ttf is not None else VLA_CACHE
        if self.kv_reuse:
            return TTF_KQV
        return "ttf" if self.ttf is not None else "off"

    @property
    def reuses_kv(self) -> bool:
        """Whether the model keeps a decoder cache across steps (VLA-Cache or ttf-kqv)."""
        return self.vla_cache is not None or self.kv_reuse

    def to_dict(self) -> dict:
        d = self.ttf.to_dict() if self.ttf is not None else {}
        d.update(
            setting=self.kind,
            vla_cache=self.vla_cache.to_dict() if self.vla_cache is not None else None,
            kv_reuse=self.kv_reuse,
            reuse_towers=self.reuse_towers,
        )
        return d

# Short names accepted in overrides.
TTF_ALIASES = {"K": "keyframe", "k": "topk", "layer": "attention_layer", "attention": "attention_source"}
VLA_CACHE_ALIASES = {
    "layer": "attention_layer",
    "sim": "static_threshold",
    "static": "static_topk",
    "evict": "evict_topk",
    "layers": "reuse_layers",
    "growth": "growth_factor",
    "rate": "fused_share",
    "fusion_rate": "fused_share",  # its name before it was told apart from the measured fusion rate
    "limit": "fusion_limit",
    "rank": "fusion_rank",
}
_FUSION_FIELDS = ("fused_share", "fusion_limit", "fusion_rank")  # how vla-cache+ttf fuses; not VLA-Cache's own


# ---------------------------------------------------------------------------------------------- syntax


def parse_bool(key: str, raw: str) -> bool:
    value = raw.lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"override {key}={raw!r}: expected 1/0, true/false, yes/no or on/off")


def parse_value(key: str, raw: str, current):
    """One override value, typed like the field's current value (`none`/`all` for max_text_rows)."""
    if key == "max_text_rows" and raw.lower() in ("none", "all"):
        return None
    if key == "reuse_layers":
        try:
            return tuple(int(part) for part in raw.replace("+", "/").split("/") if part.strip())
        except ValueError:
            raise ValueError(f"override {key}={raw!r}: expected layer indices separated by '/', e.g. 2/6/9/11") from None
    if isinstance(current, bool):
        return parse_bool(key, raw)
    if isinstance(current, int) or key == "max_text_rows":
        try:
            return int(raw)
        except ValueError:
            raise ValueError(f"override {key}={raw!r}: expected an integer") from None
    if isinstance(current, float):
        try:
            return float(raw)
        except ValueError:
            raise ValueError(f"override {key}={raw!r}: expected a number") from None
    return raw


def is_setting_name(label: str) -> bool:
    """Whether a label names one of SETTING_NAMES (with or without overrides)."""
    return label.strip().partition(":")[0].strip() in SETTING_NAMES


# ---------------------------------------------------------------------------------------------- labels


def parse_ttf(label: str) -> TTFConfig | None:
    """`off`, a TTF preset, or `preset:key=value,...` -> TTFConfig (None for off)."""
    label = label.strip()
    if label == OFF:
        return None
    name, _, overrides = label.partition(":")
    name = name.strip()
    if name in SETTING_NAMES:
        raise ValueError(
            f"{name!r} is an inference setting (TTF/VLA-Cache with K/V reuse), not a TTF preset: pass the label to "
            f"OpenVLAPolicy(checkpoint, setting={name!r}) or parse it with ttf_vla.settings.parse_setting"
        )
    if name not in PRESETS:
        raise ValueError(f"unknown TTF preset {name!r}; accepted: {', '.join(PRESETS)} (or 'off'; settings: {', '.join(SETTING_NAMES)})")
    config = PRESETS[name]
    fields = [f.name for f in dataclasses.fields(TTFConfig)]
    changes = {}
    for key, raw in split_overrides(overrides, label):
        full = TTF_ALIASES.get(key, key)
        if full not in fields:
            raise ValueError(
                f"bad TTF override {key}={raw!r} in {label!r}; write key=value with key one of: {', '.join(fields)} "
                f"(aliases: {', '.join(f'{a}={b}' for a, b in TTF_ALIASES.items())})"
            )
        changes[full] = parse_value(full, raw, getattr(config, full))
    return config.replace(**changes)


def parse_setting(spec: str | TTFConfig | InferenceSetting | None) -> InferenceSetting:
    """Any `--ttf` label (or a TTFConfig / InferenceSetting / None) -> InferenceSetting. A label is read once
    here: what it names (`explicit`) travels with the object, for `with_checkpoint_defaults`."""
    if isinstance(spec, InferenceSetting):
        return spec
    if spec is None or isinstance(spec, TTFConfig):
        return InferenceSetting(ttf=spec)
    if not isinstance(spec, str):
        raise TypeError(f"a setting must be a label, a TTFConfig, an InferenceSetting or None, got {type(spec).__name__}")
    setting = _parse_label(spec.strip())
    return dataclasses.replace(setting, label=spec.strip(), explicit=_named_fields(spec.strip()))


def _named_fields(label: str) -> frozenset[str]:
    """The fields a label's overrides set, by their full names."""
    overrides = label.partition(":")[2]
    return frozenset(TTF_ALIASES.get(k, VLA_CACHE_ALIASES.get(k, k)) for k, _ in split_overrides(overrides, label))


def _parse_label(label: str) -> InferenceSetting:
    name, _, overrides = label.partition(":")
    name = name.strip()
    if name not in SETTING_NAMES:
        return InferenceSetting(ttf=parse_ttf(label), label=label)
    items = split_overrides(overrides, label)
    if name == TTF_KQV:
        towers = False
        ttf_items = []
        for key, raw in items:
            if key in ("towers", "reuse_towers"):
                towers = parse_bool(key, raw)
            else:
                ttf_items.append(f"{key}={raw}")
        ttf = parse_ttf("libero" + (":" + ",".join(ttf_items) if ttf_items else ""))
        return InferenceSetting(ttf=ttf, kv_reuse=True, reuse_towers=towers, label=label)

    keyframe, refresh = PRESETS["libero"].keyframe, PRESETS["libero"].refresh
    changes = {}
    fields = [f.name for f in dataclasses.fields(VLACacheConfig)]
    defaults = VLACacheConfig()
    for key, raw in items:
        if name == VLA_CACHE_TTF and TTF_ALIASES.get(key, key) == "keyframe":
            keyframe = parse_value("keyframe", raw, 0)
            continue
        if name == VLA_CACHE_TTF and key == "refresh":
            refresh = raw
            continue
        full = VLA_CACHE_ALIASES.get(key, key)
        if full not in fields:
            accepted = fields + (["keyframe (K)", "refresh"] if name == VLA_CACHE_TTF else [])
            raise ValueError(
                f"bad override {key}={raw!r} in {label!r}; {name} accepts: {', '.join(accepted)} "
                f"(aliases: {', '.join(f'{a}={b}' for a, b in VLA_CACHE_ALIASES.items())})"
                + ("; VLA-Cache has no keyframes" if name == VLA_CACHE and TTF_ALIASES.get(key, key) in ("keyframe", "refresh") else "")
            )
        if name == VLA_CACHE and full in _FUSION_FIELDS:
            raise ValueError(f"{key} in {label!r} sets how TTF fuses on VLA-Cache; it applies to {VLA_CACHE_TTF} only")
        changes[full] = parse_value(full, raw, getattr(defaults, full))
    vla = VLACacheConfig(**changes)
    ttf = importance_ttf_config(vla, keyframe, refresh) if name == VLA_CACHE_TTF else None
    return InferenceSetting(ttf=ttf, vla_cache=vla, label=label)


def parse_setting_list(spec: str) -> list[tuple[str, InferenceSetting]]:
    """A comma-separated list of labels -> [(label, InferenceSetting)], e.g. for `eval libero --ttf`."""
    labels = split_label_list(spec)
    if not labels:
        raise ValueError("no setting given; accepted: off, a TTF preset, vla-cache, vla-cache+ttf or ttf-kqv, each with :key=value")
    return [(label, parse_setting(label)) for label in labels]


def with_checkpoint_defaults(spec, attention_layer: int | None, reuse_layers: tuple[int, ...] | None = None) -> InferenceSetting:
    """The setting `spec` (a label is parsed, once) reading attention at decoder `attention_layer` unless its
    label named a layer itself, and for VLA-Cache settings dropping tokens at `reuse_layers` unless it named
    those; applied to the object, the label left as the user wrote it.

    The presets' layer 15 and VLA-Cache's layers 2/6/9/11 are the 7B model's (of 32); a checkpoint of
    another depth states its own, and labels that leave them out get those. Settings built by hand (configs
    the caller built: no `explicit`) and `off` are returned as they are.
    """
    setting = parse_setting(spec)
    if setting.explicit is None or setting.kind == OFF:
        return setting
    named, ttf, vla = setting.explicit, setting.ttf, setting.vla_cache
    if vla is not None:
        changes = {}
        if attention_layer is not None and "attention_layer" not in named:
            changes["attention_layer"] = attention_layer
        if reuse_layers is not None and "reuse_layers" not in named:
            changes["reuse_layers"] = tuple(reuse_layers)
        vla = dataclasses.replace(vla, **changes)
        ttf = importance_ttf_config(vla, ttf.keyframe, ttf.refresh) if ttf is not None else None  # vla-cache+ttf's follows
    elif attention_layer is not None and "attention_layer" not in named:
        ttf = ttf.replace(attention_layer=attention_layer)
    return dataclasses.replace(setting, ttf=ttf, vla_cache=vla)
