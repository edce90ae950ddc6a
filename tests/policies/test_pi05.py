"""pi0.5 as a policy (`Pi0Policy` on a pi05 checkpoint): the state normalised with q01/q99 and written into the
prompt in 256 bins, no state tensor, the actions back through the quantiles; batching; the registry's entry and
`make-tiny-checkpoint --arch pi05`."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ttf_vla.cli import main
from ttf_vla.models.pi0 import random_pi0_checkpoint
from ttf_vla.policies import (Observation, Pi0Policy, family_for, family_named, family_of, infer_batch,
                              inspect_any_checkpoint, load_any_checkpoint, policy_for)

TEXT = "put the bowl on the plate"
PRIMARY, WRIST = "observation.images.image", "observation.images.image2"


@pytest.fixture(scope="module")
def pi05():
    return random_pi0_checkpoint("tiny", seed=4, variant="pi05")


def observation(pi05, seed=0, **changes):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for c in ("primary", "wrist")}
    s = pi05.stats["observation.state"]
    proprio = s["q01"] + rng.uniform(0.0, 1.0, 8) * (s["q99"] - s["q01"])
    proprio[0] = s["q01"][0] - 0.1 * (s["q99"][0] - s["q01"][0])  # below q01: bin -1, not clipped
    return Observation(**{"images": images, "instruction": TEXT, "proprio": proprio, **changes})


def test_infer_is_the_models_step_with_the_state_in_the_prompt(pi05):
    policy = Pi0Policy(pi05)
    seen = observation(pi05)
    chunk = policy.infer(seen)
    assert chunk.shape == (50, 7) and chunk.dtype == np.float64
    # By hand: LeRobot's QUANTILES in float32, padded to 32 with zeros, binned into the prompt.
    q = {k: torch.tensor(v, dtype=torch.float32) for k, v in pi05.stats["observation.state"].items()}
    normalised = 2.0 * (torch.tensor(seen.proprio, dtype=torch.float32) - q["q01"]) / (q["q99"] - q["q01"]) - 1.0
    state = np.zeros(32, dtype=np.float32)
    state[:8] = normalised.numpy()
    bins = np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1
    assert bins[0] == -1 and (bins[8:] == 128).all()  # out of range is its own bin; the padding is 0.0 -> 128
    prompt = f"Task: {TEXT}, State: {' '.join(map(str, bins))};\nAction: "
    assert pi05.tokenizer.prompt(TEXT, state) == prompt
    tokens, mask = pi05.tokenizer.encode(TEXT, states=state)
    images = {key: F.interpolate(torch.from_numpy(seen.images[c]).permute(2, 0, 1)[None].float() / 255, size=(224, 224),
                                 mode="bilinear", align_corners=False).clamp(0, 1) * 2 - 1
              for c, key in (("primary", PRIMARY), ("wrist", WRIST))}
    noise = torch.randn(1, 50, 32, generator=torch.Generator().manual_seed(0))
    actions = pi05.model.step(images, None, tokens, mask, None, noise).actions[0, :, :7].float()
    a = {k: torch.tensor(v, dtype=torch.float32) for k, v in pi05.stats["action"].items()}
    expected = ((actions + 1.0) * (a["q99"] - a["q01"]) / 2.0 + a["q01"]).double().numpy()
    np.testing.assert_array_equal(chunk, expected)
    assert policy.last.step == 0 and policy.last.flops > 0


def test_the_state_reaches_the_chunk_through_its_bins(pi05):
    seen = observation(pi05)
    s = pi05.stats["observation.state"]
    width = (s["q99"] - s["q01"]) / 128  # one bin, in dataset units
    nudged = Observation(seen.images, TEXT, seen.proprio + width * 3)
    a, b = Pi0Policy(pi05), Pi0Policy(pi05)
    assert not np.array_equal(a.infer(seen), b.infer(nudged))


def test_a_pi05_batch_answers_each_stream_as_alone(pi05):
    settings = ["libero", "off"]
    streams = [Pi0Policy(pi05, setting=s, seed=i) for i, s in enumerate(settings)]
    alone = [Pi0Policy(pi05, setting=s, seed=i) for i, s in enumerate(settings)]
    seen = [observation(pi05, seed=i) for i in range(2)]
    for answer, policy, o in zip(infer_batch(streams, seen), alone, seen):
        np.testing.assert_allclose(answer, policy.infer(o), atol=1e-5, rtol=0)


def test_the_registry_and_the_cli_know_pi05(tmp_path, capsys):
    assert main(["make-tiny-checkpoint", "--arch", "pi05", str(tmp_path / "pi05")]) == 0
    assert "pi0.5" in capsys.readouterr().out
    path = tmp_path / "pi05"
    assert family_of(path).name == "pi05" and family_named("pi05").title == "pi0.5"
    assert family_of(path).inputs(inspect_any_checkpoint(path)) == (("primary", "wrist"), 8)
    loaded = load_any_checkpoint(path, dtype=torch.float32)
    assert family_for(loaded).name == "pi05" and family_for(inspect_any_checkpoint(path)).title == "pi0.5"
    assert family_for(random_pi0_checkpoint("tiny", seed=0)).name == "pi0"  # the same types, told by the config
    policy = policy_for(loaded, setting="libero")
    assert isinstance(policy, Pi0Policy) and policy.model.config.pi05
    assert policy.infer(observation(policy.checkpoint)).shape == (50, 7)
