"""Policies: the one interface every model family implements (`base`), each family's policy, and the registry
that maps a checkpoint to its family. Evaluation, serving, collection and the CLI talk to these only."""

from .base import (EpisodePolicy, Observation, Policy, QueryRecord, SwitchableTTF, check_observation, infer_batch,
                   restart_on_failure, shared_model)
from .oft import OFTPolicy, act_chunk_batch, oft_setting
from .openvla import OpenVLAPolicy, act_batch, setting_for
from .pi0 import Pi0Policy, pi0_setting
from .registry import (FAMILIES, Family, check_setting, family_for, family_named, family_of, inspect_any_checkpoint, load_any_checkpoint,
                       libero_protocol_of, norm_stats_of, policy_for, refuse_unnorm_key, unnorm_keys_of)

__all__ = ["FAMILIES", "EpisodePolicy", "Family", "OFTPolicy", "Observation", "OpenVLAPolicy", "Pi0Policy", "Policy", "QueryRecord",
           "SwitchableTTF", "act_batch", "act_chunk_batch", "check_observation", "check_setting", "family_for", "family_named", "family_of",
           "infer_batch", "inspect_any_checkpoint", "libero_protocol_of", "load_any_checkpoint", "norm_stats_of", "oft_setting", "pi0_setting", "policy_for",
           "refuse_unnorm_key", "restart_on_failure", "setting_for", "shared_model", "unnorm_keys_of"]
