import numpy as np
import pytest

from ttf_vla.envs.preprocess import policy_action, postprocess_action
from ttf_vla.models.openvla.actions import ActionTokenizer, unnormalize
from ttf_vla.training.data import action_statistics, load_demos, normalize


def test_policy_action_inverts_postprocess():
    libero = np.array([[0.3, -0.2, 0.1, 0, 0, 0, -1.0], [0.0, 0.5, -0.7, 0, 0, 0, 1.0]])
    ours = policy_action(libero)
    assert ours[:, 6].tolist() == [1.0, 0.0]  # OpenVLA: 1 open, 0 closed
    np.testing.assert_array_equal(postprocess_action(ours), libero)
    with pytest.raises(ValueError, match="7 values"):
        policy_action(np.zeros(6))


def test_tokens_decode_back_to_the_demo_actions(fake_demos):
    data = load_demos(fake_demos, "libero_object_no_noops")
    stats = data.norm_stats["libero_object_no_noops"]
    assert stats["action"]["mask"] == [True] * 6 + [False]
    decoded = unnormalize(ActionTokenizer().decode(data.action_tokens.numpy()), stats)
    from ttf_vla.demos.store import kept_episodes, read_episode

    actions = np.concatenate([policy_action(read_episode(p).actions) for p in kept_episodes(fake_demos)])
    inside = (actions >= np.array(stats["action"]["q01"])) & (actions <= np.array(stats["action"]["q99"]))
    span = np.array(stats["action"]["q99"]) - np.array(stats["action"]["q01"])
    # One bin is 2/255 of the normalised range; dims with no spread (rotations) decode to their constant.
    error = np.abs(decoded - actions)
    assert np.all((error[:, :3] <= span[:3] / 255 + 1e-6) | ~inside[:, :3])
    np.testing.assert_allclose(decoded[:, 3:6], 0.0, atol=1e-7)
    assert postprocess_action(decoded)[:, 6].tolist() == postprocess_action(actions)[:, 6].tolist()
    assert data.instructions and data.prompt_index.max() == len(data.instructions) - 1
    assert len(data) == len(actions) and data.frames.shape[1:] == (224, 224, 3)


def test_statistics_follow_openvla_format():
    a = np.random.default_rng(0).normal(size=(500, 7))
    s = action_statistics(a, num_trajectories=5)
    assert set(s["action"]) == {"mean", "std", "max", "min", "q01", "q99", "mask"}
    assert s["num_transitions"] == 500 and s["num_trajectories"] == 5
    n = normalize(a, s)
    assert n[:, :6].min() >= -1 and n[:, :6].max() <= 1
    np.testing.assert_array_equal(n[:, 6], a[:, 6])  # the gripper is not normalised


def test_load_demos_needs_a_demos_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="demos.json"):
        load_demos(tmp_path, "libero_object_no_noops")


def test_load_demos_keeps_only_the_chosen_tasks(fake_demos):
    everything = load_demos(fake_demos, "libero_object_no_noops")
    ketchup = load_demos(fake_demos, "libero_object_no_noops", tasks=[1])
    assert ketchup.instructions == ["pick up the ketchup and place it in the basket"]
    assert ketchup.episodes == 3 and len(ketchup) == len(everything) // 2
    # The statistics are those of the chosen tasks' actions only.
    assert ketchup.norm_stats["libero_object_no_noops"]["num_transitions"] == len(ketchup)
    with pytest.raises(ValueError, match=r"no kept episodes of tasks \[5\]; they hold tasks \[0, 1\]"):
        load_demos(fake_demos, "libero_object_no_noops", tasks=[5])


def test_task_folders_take_a_task_from_the_named_folders_alone(tmp_path):
    from .conftest import write_fake_demos

    old = write_fake_demos(tmp_path / "demos", episodes_per_task=2)
    new = write_fake_demos(tmp_path / "demos-ketchup", episodes_per_task=3, steps=4, seed=1)
    both = load_demos([old, new], "libero_object_no_noops")
    replaced = load_demos([old, new], "libero_object_no_noops", task_folders={1: {"demos-ketchup"}})
    # Task 0 from both folders (2 + 3 episodes), task 1 (the ketchup) from the new folder alone (3).
    assert both.episodes == 10 and replaced.episodes == 8
    counts = {t: int((replaced.task_index == t).sum()) for t in (0, 1)}
    assert counts == {0: 2 * 6 + 3 * 4, 1: 3 * 4}
    only = load_demos([old, new], "libero_object_no_noops", tasks=[1], task_folders={1: {"demos-ketchup"}})
    assert only.episodes == 3 and only.digest != load_demos([old, new], "libero_object_no_noops", tasks=[1]).digest
    with pytest.raises(ValueError, match="not among the demos folders"):
        load_demos([old, new], "libero_object_no_noops", task_folders={1: {"demos-bbq"}})
    empty = write_fake_demos(tmp_path / "empty", episodes_per_task=0)
    with pytest.raises(ValueError, match="hold no kept episode of it"):
        load_demos([old, empty], "libero_object_no_noops", task_folders={1: {"empty"}})
    twin = write_fake_demos(tmp_path / "other" / "demos", episodes_per_task=1)
    with pytest.raises(ValueError, match="several demos folders end in that name"):
        load_demos([old, twin], "libero_object_no_noops", task_folders={0: {"demos"}})
