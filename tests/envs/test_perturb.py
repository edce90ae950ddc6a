"""Perturbation labels, the frame perturbations (pure numpy) and the scene changes on a MuJoCo model."""

import numpy as np
import pytest

from ttf_vla.envs.perturb import (
    KINDS,
    FramePerturber,
    apply_scene,
    episode_seed,
    marked_srgb_textures,
    parse_perturbation,
    parse_perturbation_list,
    png_marks_srgb,
    srgb_to_linear,
)

FRAME_LABELS = ["noise:std=0.05", "flicker:amp=0.2", "occlude:size=0.3,p=1,frames=3", "stall:p=1", "jitter:px=4", "jpeg:q=10"]


def frames(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(30, 220, (64, 64, 3), dtype=np.uint8) for _ in range(n)]


def run(label, inputs, seed=(7, 1, 2, 3, 4)):
    perturb = FramePerturber(parse_perturbation(label), seed)
    return [perturb(frame, step) for step, frame in enumerate(inputs)]


def test_labels_are_canonical_with_defaults_filled_in():
    assert parse_perturbation(" noise:std=0.050 ").label == "noise:std=0.05"
    assert parse_perturbation("occlude:size=0.2").label == "occlude:size=0.2,p=0.05,frames=10"
    assert parse_perturbation("occlude:frames=4,size=0.2").label == "occlude:size=0.2,p=0.05,frames=4"
    assert parse_perturbation("camera:dz=0.1").label == "camera:dx=0,dy=0,dz=0.1"
    assert parse_perturbation("camera:dx=0.03,dy=-0.04").strength == pytest.approx(0.05)
    assert parse_perturbation("jpeg:q=20").strength == 20 and parse_perturbation("jpeg:q=20").scene is False
    assert parse_perturbation("light:scale=0.5").scene is True
    assert set(KINDS) == {"noise", "flicker", "occlude", "stall", "jitter", "jpeg", "light", "camera", "texture"}
    assert parse_perturbation("texture:srgb=0.5").label == "texture:srgb=0.5,gain=0,marked=0"
    assert parse_perturbation("texture:srgb=0.5").strength == 0.5 and parse_perturbation("texture:marked=1").strength == 1


def test_a_list_splits_at_commas_and_keeps_each_labels_keys():
    labels = [p.label for p in parse_perturbation_list("noise:std=0.02,occlude:size=0.2,p=0.1,stall:p=0.5")]
    assert labels == ["noise:std=0.02", "occlude:size=0.2,p=0.1,frames=10", "stall:p=0.5"]


@pytest.mark.parametrize(
    "label, message",
    [
        ("noise:std=-1", r"std=-1 is outside \(0, 1\]"),
        ("noise:std=0", r"outside \(0, 1\]"),
        ("noise:std=nan", "outside"),
        ("noise", "needs std=.."),
        ("noise:sigma=0.1", "unknown key 'sigma'; noise takes std"),
        ("noise:std=abc", "not a number"),
        ("jitter:px=1.5", "not an integer"),
        ("jpeg:q=0", r"outside \[1, 100\]"),
        ("blur:radius=2", "unknown perturbation 'blur'.*accepted: noise:std=.."),
        ("camera:dx=0", "moves the camera by nothing"),
        ("texture:gain=0", "changes no texture"),
        ("texture:srgb=1.5", r"srgb=1.5 is outside \[0, 1\]"),
        ("texture:marked=2", r"outside \[0, 1\]"),
        ("occlude:size", "write key=value"),
    ],
)
def test_bad_labels_are_refused_with_what_is_accepted(label, message):
    with pytest.raises(ValueError, match=message):
        parse_perturbation(label)


def test_a_list_refuses_repeats_and_emptiness():
    with pytest.raises(ValueError, match="twice"):
        parse_perturbation_list("noise:std=0.05,noise:std=0.050")
    with pytest.raises(ValueError, match="names no perturbation"):
        parse_perturbation_list(" , ")


@pytest.mark.parametrize("label", FRAME_LABELS)
def test_every_frame_perturbation_changes_frames_and_repeats_exactly(label):
    inputs = frames()
    first, again = run(label, inputs), run(label, inputs)
    assert all(np.array_equal(a, b) for a, b in zip(first, again))  # a function of (episode seed, step)
    assert all(out.dtype == np.uint8 and out.shape == frame.shape for out, frame in zip(first, inputs))
    assert any(not np.array_equal(out, frame) for out, frame in zip(first, inputs))
    assert all(np.array_equal(frame, original) for frame, original in zip(inputs, frames()))  # inputs untouched


@pytest.mark.parametrize("label", ["noise:std=0.05", "flicker:amp=0.2", "occlude:size=0.3,p=0.5,frames=2", "jitter:px=4"])
def test_another_episode_gets_another_draw(label):
    inputs = frames()
    assert any(not np.array_equal(a, b) for a, b in zip(run(label, inputs), run(label, inputs, seed=(7, 1, 2, 4, 4))))


def test_the_draw_does_not_depend_on_the_frames_so_paired_settings_share_it():
    """Two settings of a pair see different frames once their trajectories part; the noise, the occluder,
    the shift and the stalled steps stay the same, because they are drawn from (episode, step) alone."""
    a, b = frames(seed=1), frames(seed=2)
    grey_a = [np.full_like(f, 128) for f in a]
    grey_b = [np.full_like(f, 100) for f in b]
    noisy_a, noisy_b = run("noise:std=0.02", grey_a), run("noise:std=0.02", grey_b)
    assert all(np.array_equal(x.astype(int) - 128, y.astype(int) - 100) for x, y in zip(noisy_a, noisy_b))
    stalled_a = [np.array_equal(o, f) for o, f in zip(run("stall:p=0.5", a), a)]
    stalled_b = [np.array_equal(o, f) for o, f in zip(run("stall:p=0.5", b), b)]
    assert stalled_a == stalled_b and not all(stalled_a) and stalled_a[0]


def test_noise_has_the_stated_strength():
    grey = [np.full((128, 128, 3), 128, np.uint8)]
    out = run("noise:std=0.05", grey)[0].astype(float) - 128
    assert out.std() == pytest.approx(0.05 * 255, rel=0.05) and abs(out.mean()) < 0.5


def test_flicker_shifts_the_whole_frame_by_one_offset_within_its_amplitude():
    grey = [np.full((16, 16, 3), 128, np.uint8) for _ in range(20)]
    offsets = [np.unique(out.astype(int) - 128) for out in run("flicker:amp=0.1", grey)]
    assert all(len(o) == 1 and abs(o[0]) <= round(0.1 * 255) for o in offsets)
    assert len({int(o[0]) for o in offsets}) > 5


def test_an_occluder_stays_its_frames_in_one_place_then_a_new_one_comes():
    inputs = frames(7)
    outputs = run("occlude:size=0.25,p=1,frames=3", inputs)
    masks = [np.any(o != f, axis=2) for o, f in zip(outputs, inputs)]
    assert all(m.sum() == 16 * 16 for m in masks)  # a 16 x 16 square (0.25 of 64) on every step, p = 1
    assert np.array_equal(masks[0], masks[1]) and np.array_equal(masks[1], masks[2])
    assert not np.array_equal(masks[2], masks[3]) or not np.array_equal(outputs[2][masks[2]], outputs[3][masks[3]])


def test_a_stalled_camera_repeats_the_frame_it_delivered_last():
    inputs = frames(4)
    outputs = run("stall:p=1", inputs)
    assert np.array_equal(outputs[0], inputs[0])  # nothing to repeat at the first step
    assert all(np.array_equal(o, inputs[0]) for o in outputs)


def test_jitter_is_a_translation_with_repeated_edges():
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    for out in run("jitter:px=3", [frame] * 8):
        found = [
            (dy, dx) for dy in range(-3, 4) for dx in range(-3, 4)
            if np.array_equal(out[3:-3, 3:-3], frame[3 + dy : 37 + dy, 3 + dx : 37 + dx])
        ]
        assert len(found) == 1


def test_steps_must_come_in_order():
    perturb = FramePerturber(parse_perturbation("noise:std=0.1"), (0,))
    perturb(frames(1)[0], 0)
    with pytest.raises(ValueError, match="expected step 1"):
        perturb(frames(1)[0], 2)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        perturb(np.zeros((8, 8), np.uint8), 1)


def test_scene_and_frame_perturbations_are_not_interchangeable():
    with pytest.raises(ValueError, match="changes the scene at reset"):
        FramePerturber(parse_perturbation("light:scale=0.5"), (0,))
    with pytest.raises(ValueError, match="perturbs frames"):
        apply_scene(object(), parse_perturbation("noise:std=0.1"), "agentview")


def test_the_episode_seed_ignores_the_setting_and_follows_everything_else():
    base = episode_seed(7, "libero_object", 2, 5, "noise:std=0.05")
    assert base == episode_seed(7, "libero_object", 2, 5, "noise:std=0.05")
    others = [episode_seed(8, "libero_object", 2, 5, "noise:std=0.05"), episode_seed(7, "libero_goal", 2, 5, "noise:std=0.05"),
              episode_seed(7, "libero_object", 3, 5, "noise:std=0.05"), episode_seed(7, "libero_object", 2, 6, "noise:std=0.05"),
              episode_seed(7, "libero_object", 2, 5, "noise:std=0.1")]
    assert base not in others


SCENE = """
<mujoco>
  <visual><headlight ambient="0.1 0.1 0.1" diffuse="0.4 0.4 0.4" specular="0.2 0.2 0.2"/></visual>
  <worldbody>
    <light name="top" pos="0 0 3" diffuse="0.8 0.8 0.8" ambient="0.2 0.2 0.2" specular="0.3 0.3 0.3"/>
    <camera name="agentview" pos="1 0 1.5"/>
    <geom type="plane" size="1 1 0.1"/>
  </worldbody>
</mujoco>
"""


def test_light_and_camera_change_the_model():
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(SCENE)
    apply_scene(model, parse_perturbation("light:scale=0.5"), "agentview")
    assert np.allclose(model.light_diffuse[0], 0.4) and np.allclose(model.light_ambient[0], 0.1)
    assert np.allclose(model.light_specular[0], 0.15) and np.allclose(model.vis.headlight.diffuse, 0.2)
    apply_scene(model, parse_perturbation("camera:dx=0.1,dz=-0.2"), "agentview")
    assert np.allclose(model.cam_pos[0], [1.1, 0, 1.3])
    with pytest.raises(ValueError, match="no camera 'frontview'"):
        apply_scene(model, parse_perturbation("camera:dx=0.1"), "frontview")


TEXTURED = """
<mujoco>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.8 0.5 0.2" rgb2="0.1 0.6 0.9" width="8" height="8"/>
    <texture name="wall" type="2d" builtin="flat" rgb1="0.5 0.5 0.5" width="4" height="4"/>
    <material name="floor" texture="floor"/>
  </asset>
  <worldbody><geom type="plane" size="1 1 0.1" material="floor"/></worldbody>
</mujoco>
"""


def _textures(model):
    return model.tex_data.copy().astype(int)


def test_an_srgb_reading_decodes_every_byte_by_the_srgb_curve():
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(TEXTURED)
    before = _textures(model)
    apply_scene(model, parse_perturbation("texture:srgb=1"), "agentview", np.random.default_rng(0))
    expected = np.rint(srgb_to_linear(before / 255.0) * 255)
    assert np.array_equal(_textures(model), expected) and (expected <= before).all() and (expected < before).any()
    assert srgb_to_linear(np.array([0.0, 0.5, 1.0])) == pytest.approx([0.0, 0.21404, 1.0], abs=1e-5)


def test_texture_draws_repeat_with_the_seed_and_differ_across_seeds():
    mujoco = pytest.importorskip("mujoco")
    label = parse_perturbation("texture:srgb=0.5,gain=0.3")
    results = []
    for seed in (1, 1, 2):
        model = mujoco.MjModel.from_xml_string(TEXTURED)
        apply_scene(model, label, "agentview", np.random.default_rng(seed))
        results.append(_textures(model))
    assert np.array_equal(results[0], results[1]) and not np.array_equal(results[0], results[2])
    plain = _textures(mujoco.MjModel.from_xml_string(TEXTURED))
    # Each byte lies between its sRGB reading at gain 0.7 and itself at gain 1.3.
    assert (results[0] <= np.minimum(255, np.rint(1.3 * plain))).all()
    assert (results[0] >= np.floor(0.7 * srgb_to_linear(plain / 255.0) * 255)).all()
    with pytest.raises(ValueError, match="pass the episode's rng"):
        apply_scene(mujoco.MjModel.from_xml_string(TEXTURED), label, "agentview")


def test_marked_reads_as_srgb_only_the_pngs_with_an_srgb_chunk(tmp_path):
    mujoco = pytest.importorskip("mujoco")
    from PIL import Image

    pixels = np.random.default_rng(0).integers(30, 250, (8, 8, 3), dtype=np.uint8)
    marked, plain = tmp_path / "marked.png", tmp_path / "plain.png"
    _png_with_srgb_chunk(pixels, marked)
    Image.fromarray(pixels).save(plain)
    assert png_marks_srgb(marked) and not png_marks_srgb(plain)
    xml = f"""<mujoco><asset>
      <texture name="a" type="2d" file="{marked}"/><texture name="b" type="2d" file="{plain}"/>
      </asset><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>"""
    assert marked_srgb_textures(xml) == {"a"}
    model = mujoco.MjModel.from_xml_string(xml)
    before = _textures(model)
    apply_scene(model, parse_perturbation("texture:marked=1"), "agentview", xml=xml)
    after, size = _textures(model), pixels.size
    assert np.array_equal(after[:size], np.rint(srgb_to_linear(before[:size] / 255.0) * 255))
    assert np.array_equal(after[size:], before[size:])
    with pytest.raises(ValueError, match="pass the model's XML"):
        apply_scene(model, parse_perturbation("texture:marked=1"), "agentview")


def _png_with_srgb_chunk(pixels, path):
    """A PNG with an sRGB chunk after IHDR, as image editors write them."""
    import io
    import struct
    import zlib

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    data = buffer.getvalue()
    ihdr_end = 8 + 8 + 13 + 4
    chunk = b"sRGB" + b"\x00"
    srgb = struct.pack(">I", 1) + chunk + struct.pack(">I", zlib.crc32(chunk))
    path.write_bytes(data[:ihdr_end] + srgb + data[ihdr_end:])
