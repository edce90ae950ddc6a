import pytest

from ttf_vla.settings import parse_ttf



def _episode(setting="off", suite="libero_object", task=0, init_state=0, success=True, error=None, **extra):
    config = parse_ttf(setting)
    record = {
        "suite": suite,
        "task": task,
        "task_name": f"task_{task}",
        "instruction": "pick up the ketchup",
        "init_state": init_state,
        "setting": setting,
        "ttf": config.to_dict() if config is not None else None,
        "success": success,
        "steps": 100,
        "error": error,
        "fusion_rate": 0.0,
        "reused_slots": 0,
        "total_slots": 51200,
        "policy_ms": 15000.0,
        "env_ms": 6000.0,
        "episode_s": 21.0,
        "seed": 7,
        "max_steps": 280,
    }
    record.update(extra)
    return record


def _paired_case():
    """10 pairs: 3 both succeed, 4 only TTF, 1 only the baseline, 2 both fail; plus unpaired noise."""
    outcomes = [(True, True)] * 3 + [(False, True)] * 4 + [(True, False)] + [(False, False)] * 2
    episodes = []
    for init, (base, ttf) in enumerate(outcomes):
        episodes.append(_episode("off", init_state=init, success=base))
        episodes.append(_episode("libero", init_state=init, success=ttf))
    episodes.append(_episode("libero", init_state=50, success=True))  # no baseline partner
    episodes.append(_episode("off", init_state=51, success=False))  # no TTF partner
    episodes.append(_episode("libero", init_state=52, success=True))  # partner errored
    episodes.append(_episode("off", init_state=52, success=False, error="RuntimeError: env crashed"))
    return episodes


@pytest.fixture
def episode():
    """A finished episode line: `episode(setting, suite=..., init_state=..., success=..., **fields)`."""
    return _episode


@pytest.fixture
def paired_case():
    """10 pairs of `off` and `libero` (3 both, 4 only TTF, 1 only the baseline, 2 neither) and unpaired noise."""
    return _paired_case
