"""Which model family a checkpoint holds, and everything a caller needs of the family, in one table.

A new family is a model folder (`models/<family>/`: its modules, checkpoint loader and inspector), a policy
module beside these (`policies/<family>.py`, implementing `policies.base`) and one `Family` entry below. No
caller outside the families and this table tests which family it holds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..models.oft import (OFTCheckpoint, OFTConfig, camera_names, inspect_oft_checkpoint, is_oft_checkpoint, load_oft_checkpoint,
                          make_oft_checkpoint)
from ..models.openvla import Checkpoint, OpenVLAConfig, inspect_checkpoint, load_checkpoint, make_checkpoint
from ..models.pi0 import (Pi0Checkpoint, Pi0Config, inspect_pi0_checkpoint, is_pi0_checkpoint, load_pi0_checkpoint,
                          make_pi0_checkpoint)
from ..settings import InferenceSetting
from .oft import OFTPolicy, oft_setting
from .openvla import OpenVLAPolicy, setting_for
from .pi0 import CAMERAS as PI0_CAMERAS, Pi0Policy, pi0_setting


@dataclass(frozen=True)
class Family:
    name: str  # as `make-tiny-checkpoint --arch` names it
    title: str
    holds: Callable[[Path], bool]  # whether a checkpoint directory is this family's
    inspect: Callable[[Path], Any]  # its config, no weights read
    load: Callable[..., Any]  # (path, dtype=, device=) -> the loaded checkpoint
    policy: type  # policy(checkpoint, setting=, keep_history=)
    config_type: type
    checkpoint_type: type
    setting_for: Callable[[Any, Any], InferenceSetting]  # (label or setting, config): what it means there, or a clear error
    # {unnorm key: action (and proprio) statistics} of an inspected config; None for a family whose checkpoints carry
    # one set (no key to choose: its observations name none).
    norm_stats: Callable[[Any], dict] | None
    inputs: Callable[[Any], tuple[tuple[str, ...], int]]  # (cameras, proprio_dim) its policy reads, from the config
    make_tiny: Callable[..., Path]  # (dir, size=, seed=): a small random checkpoint in the real layout
    # Whether the family's own deploy server prepares each image (OFT's `prepare_images_for_vla`: JPEG round trip,
    # Lanczos resize, centre crop) or hands it to the processor as it came (OpenVLA's).
    deploy_prepares_images: bool
    libero: str  # the name of what `eval libero` does around its policy: "openvla" or "openpi" (envs.protocols)
    # (loaded checkpoint, instruction) -> (its prompt's tokens, the most the model reads): a server refuses a longer
    # prompt before the query rather than let it be cut.
    prompt_length: Callable[[Any, str], tuple[int, int]]
    # For families that share their types (pi0, pi0.5): whether a loaded checkpoint's or an inspected config's
    # config is this family's (None: the types say it alone).
    claims: Callable[[Any], bool] | None = None


def _prompt_ids_length(checkpoint, instruction: str) -> tuple[int, int]:
    return len(checkpoint.tokenizer.prompt_ids(instruction)), checkpoint.model.max_prompt_tokens


def _pi0_prompt_length(checkpoint, instruction: str) -> tuple[int, int]:
    # Counted before the cut: LeRobot's processor truncates to tokenizer_max_length, which the server refuses to do.
    # pi0.5's prompt also carries the state's 32 bins: counted at their widest ("255"), the longest they can be.
    tokenizer = checkpoint.tokenizer
    state = np.ones(checkpoint.model.config.max_state_dim) if checkpoint.model.config.pi05 else None
    return tokenizer.length(instruction, state), tokenizer.max_length


OFT = Family(
    name="oft", title="OpenVLA-OFT", holds=is_oft_checkpoint, inspect=inspect_oft_checkpoint, load=load_oft_checkpoint,
    policy=OFTPolicy, config_type=OFTConfig, checkpoint_type=OFTCheckpoint, setting_for=oft_setting,
    norm_stats=lambda config: config.vla.norm_stats,
    inputs=lambda config: (camera_names(config.num_images), config.proprio_dim),
    make_tiny=make_oft_checkpoint, deploy_prepares_images=True, libero="openvla",  # OFT's run_libero_eval is OpenVLA's
    prompt_length=_prompt_ids_length,
)
# LeRobot's layout (config.json of "type": "pi0"). Its statistics are one set (no per-dataset keys), kept beside the
# model in the processor's files. Its serving clients (openpi's) send images as the checkpoint expects them; its
# LIBERO protocol is openpi's examples/libero.
PI0 = Family(
    name="pi0", title="pi0", holds=is_pi0_checkpoint, inspect=inspect_pi0_checkpoint, load=load_pi0_checkpoint,
    policy=Pi0Policy, config_type=Pi0Config, checkpoint_type=Pi0Checkpoint, setting_for=pi0_setting,
    norm_stats=None, inputs=lambda config: (PI0_CAMERAS, config.state_dim),
    make_tiny=make_pi0_checkpoint, deploy_prepares_images=False, libero="openpi",
    prompt_length=_pi0_prompt_length, claims=lambda config: not config.pi05,
)
# pi0.5 ("type": "pi05"): pi0's loader, model and policy with its variant's parts; its own entry for its directories
# and `make-tiny-checkpoint --arch pi05`; a loaded one is a Pi0Checkpoint whose config says pi05.
PI05 = Family(
    name="pi05", title="pi0.5", holds=functools.partial(is_pi0_checkpoint, types=("pi05",)),
    inspect=inspect_pi0_checkpoint, load=load_pi0_checkpoint, policy=Pi0Policy, config_type=Pi0Config,
    checkpoint_type=Pi0Checkpoint, setting_for=pi0_setting, norm_stats=None,
    inputs=lambda config: (PI0_CAMERAS, config.state_dim),
    make_tiny=functools.partial(make_pi0_checkpoint, variant="pi05"), deploy_prepares_images=False, libero="openpi",
    prompt_length=_pi0_prompt_length, claims=lambda config: config.pi05,
)
# The layout every other family here builds on, and the last entry: it takes what no other family claims, so
# that its loader names what is missing from a directory that is no checkpoint at all.
OPENVLA = Family(
    name="openvla", title="OpenVLA", holds=lambda path: True, inspect=inspect_checkpoint, load=load_checkpoint,
    policy=OpenVLAPolicy, config_type=OpenVLAConfig, checkpoint_type=Checkpoint, setting_for=setting_for,
    norm_stats=lambda config: config.norm_stats,
    inputs=lambda config: (OpenVLAPolicy.cameras, OpenVLAPolicy.proprio_dim),
    make_tiny=make_checkpoint, deploy_prepares_images=False, libero="openvla", prompt_length=_prompt_ids_length,
)
FAMILIES = (OFT, PI0, PI05, OPENVLA)


def family_named(name: str) -> Family:
    """A family by its name (`make-tiny-checkpoint --arch`)."""
    for family in FAMILIES:
        if family.name == name:
            return family
    raise ValueError(f"no model family named {name!r}; the families: {', '.join(f.name for f in FAMILIES)}")


def family_of(path: str | Path) -> Family:
    """The family of a checkpoint directory."""
    return next(family for family in FAMILIES if family.holds(Path(path)))


def family_for(checkpoint_or_config) -> Family:
    """The family of a loaded checkpoint or an inspected config."""
    for family in FAMILIES:
        if isinstance(checkpoint_or_config, family.checkpoint_type):
            config = checkpoint_or_config.model.config
        elif isinstance(checkpoint_or_config, family.config_type):
            config = checkpoint_or_config
        else:
            continue
        if family.claims is None or family.claims(config):
            return family
    raise TypeError(f"{type(checkpoint_or_config).__name__} is no checkpoint or config of a known family "
                    f"({', '.join(f.title for f in FAMILIES)})")


def inspect_any_checkpoint(path: str | Path):
    """The config of any family's checkpoint directory (no weights are kept)."""
    return family_of(path).inspect(path)


def load_any_checkpoint(path: str | Path, dtype: torch.dtype = torch.bfloat16, device: str | torch.device = "cpu"):
    return family_of(path).load(path, dtype=dtype, device=device)


def norm_stats_of(config) -> dict:
    """The action (and, where the family reads one, proprio) statistics an inspected config carries, per key."""
    family = family_for(config)
    if family.norm_stats is None:
        raise ValueError(f"{family.title} checkpoints carry one set of statistics, not one per dataset: no unnorm_key "
                         f"chooses among them")
    return family.norm_stats(config)


def unnorm_keys_of(checkpoint_or_config) -> list[str] | None:
    """The statistics keys (unnorm_key) a loaded checkpoint or an inspected config offers, sorted; None for a family
    with one set of statistics, whose observations name no key."""
    family = family_for(checkpoint_or_config)
    if family.norm_stats is None:
        return None
    if isinstance(checkpoint_or_config, family.config_type):
        return sorted(family.norm_stats(checkpoint_or_config))
    return sorted(checkpoint_or_config.norm_stats)  # a keyed family's loaded checkpoint keeps them by key


def refuse_unnorm_key(checkpoint_or_config, unnorm_key: str | None, where: str) -> None:
    """A clear error when `unnorm_key` is given for a checkpoint with one set of statistics (`where`: how it came)."""
    if unnorm_key is not None and unnorm_keys_of(checkpoint_or_config) is None:
        title = family_for(checkpoint_or_config).title
        raise ValueError(f"{where} {unnorm_key!r}: this {title} checkpoint carries one set of statistics, not one per "
                         f"dataset, so there is no key to choose; leave it out")


def libero_protocol_of(checkpoint_or_config) -> str:
    """The name of the LIBERO protocol (envs.protocols) the family of a loaded checkpoint or an inspected config
    declares."""
    return family_for(checkpoint_or_config).libero


def check_setting(spec, config) -> InferenceSetting:
    """What a setting means on a model of `config`; a clear error if it cannot run there."""
    return family_for(config).setting_for(spec, config)


def policy_for(checkpoint, setting=None, keep_history: bool = False):
    """The policy a loaded checkpoint of any family runs."""
    return family_for(checkpoint).policy(checkpoint, setting=setting, keep_history=keep_history)
