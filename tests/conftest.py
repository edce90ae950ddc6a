import importlib.util
from pathlib import Path

import pytest
import timm  # noqa: F401  (first: importing timm/torchvision after a MuJoCo EGL context is up segfaults)
import torch


@pytest.fixture(autouse=True)
def _deterministic_torch():
    # One thread: deterministic and not at the mercy of a busy second core.
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="session")
def benchmark_script():
    """Loads a script of benchmarks/ as a module by its name (they are scripts, not a package)."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"benchmark_{name}", BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    return load


@pytest.fixture(scope="session")
def tiny_checkpoint_dir(tmp_path_factory):
    from ttf_vla.models.openvla import make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("tiny") / "checkpoint", seed=0)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_checkpoint_dir):
    from ttf_vla.models.openvla import load_checkpoint

    torch.set_num_threads(1)
    return load_checkpoint(tiny_checkpoint_dir, dtype=torch.float32)


@pytest.fixture(scope="session")
def moving_frames():
    from ttf_vla.quickstart import moving_object_frames

    return moving_object_frames(num_frames=7)


@pytest.fixture
def mujoco_317(monkeypatch):
    """Pretend the installed MuJoCo is 3.17.0 (what an unpinned install gets), the rest as installed."""
    from ttf_vla.envs import simulator

    real = simulator._version
    monkeypatch.setattr(simulator, "_version", lambda name: "3.17.0" if name == "mujoco" else real(name))
