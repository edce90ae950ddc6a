"""What a `--ttf` label means: the one grammar for every inference setting and its overrides.

    off                                 plain OpenVLA
    <TTF preset>[:key=value,...]        TTF (presets: ttf_vla.fusion.PRESETS), e.g. libero:K=5,k=100
    vla-cache[:key=value,...]           VLA-Cache, no token fusion
    vla-cache+ttf[:key=value,...]       TTF whose mask comes from VLA-Cache's importance scores
    ttf-kqv[:key=value,...]             the `libero` preset + direct K/V reuse of the fused tokens

A list (`off,libero,libero:K=5,topk=100`) is split at commas; a bare `key=value` item continues the
overrides of the label before it. Values are typed like the field they set; booleans take 1/0,
true/false, yes/no or on/off. The configs themselves (validated dataclasses) live in `ttf_vla.fusion`
and `ttf_vla.reuse`; this module only reads labels into them.
"""

from __future__ import annotations

import dataclasses

from .fusion.config import PRESETS, TTFConfig
from .labels import split_label_list, split_overrides
from .reuse.config import SETTING_NAMES, TTF_KQV, VLA_CACHE, VLA_CACHE_TTF, InferenceSetting, VLACacheConfig, importance_ttf_config

OFF = "off"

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
    """Any `--ttf` label (or a TTFConfig / InferenceSetting / None) -> InferenceSetting."""
    if isinstance(spec, InferenceSetting):
        return spec
    if spec is None or isinstance(spec, TTFConfig):
        return InferenceSetting(ttf=spec)
    if not isinstance(spec, str):
        raise TypeError(f"a setting must be a label, a TTFConfig, an InferenceSetting or None, got {type(spec).__name__}")
    label = spec.strip()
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


def with_checkpoint_defaults(spec, attention_layer: int | None, reuse_layers: tuple[int, ...] | None = None):
    """`spec` reading attention at decoder `attention_layer` unless it names a layer itself, and for
    VLA-Cache settings dropping tokens at `reuse_layers` unless it names those.

    The presets' layer 15 and VLA-Cache's layers 2/6/9/11 are the 7B model's (of 32); a checkpoint of
    another depth states its own, and labels that leave them out get those. Non-string specs (configs
    the caller built) and `off` are returned unchanged.
    """
    if not isinstance(spec, str) or spec.strip() == OFF:
        return spec
    label = spec.strip()
    overrides = label.partition(":")[2]
    keys = {TTF_ALIASES.get(k, VLA_CACHE_ALIASES.get(k, k)) for k, _ in split_overrides(overrides, label)}
    added = []
    if attention_layer is not None and "attention_layer" not in keys:
        added.append(f"attention_layer={attention_layer}")
    if reuse_layers is not None and "reuse_layers" not in keys and label.partition(":")[0].strip() in (VLA_CACHE, VLA_CACHE_TTF):
        added.append("reuse_layers=" + "/".join(map(str, reuse_layers)))
    if not added:
        return spec
    return f"{label}{',' if overrides.strip() else ':'}{','.join(added)}"
