"""openpi's LIBERO images, bit for bit against openpi-client's own image_tools (the reference, test-only)."""

import numpy as np
import pytest

from ttf_vla.envs.protocols import OPENPI, OPENVLA, PROTOCOLS, protocol_named, resize_with_pad
from ttf_vla.envs.preprocess import postprocess_action, preprocess_libero_frame

image_tools = pytest.importorskip("openpi_client.image_tools")


def images():
    rng = np.random.default_rng(0)
    yield rng.integers(0, 256, (256, 256, 3), np.uint8)  # LIBERO's render size: a plain 256 -> 224 resize
    smooth = np.linspace(0, 255, 300 * 200 * 3).reshape(300, 200, 3).astype(np.uint8)
    yield smooth  # taller than wide: black bars left and right
    yield rng.integers(0, 256, (97, 161, 3), np.uint8)  # wider, odd sides: bars above and below, truncated halves
    yield rng.integers(0, 256, (64, 64, 3), np.uint8)  # an upscale
    yield rng.integers(0, 256, (224, 224, 3), np.uint8)  # already the size: unchanged


@pytest.mark.parametrize("index", range(5))
def test_resize_with_pad_is_openpi_clients_bit_for_bit(index):
    image = list(images())[index]
    ours = resize_with_pad(image, 224, 224)
    theirs = image_tools.convert_to_uint8(image_tools.resize_with_pad(image, 224, 224))
    assert ours.dtype == theirs.dtype == np.uint8 and ours.shape == theirs.shape == (224, 224, 3)
    np.testing.assert_array_equal(ours, theirs)
    if image.shape[:2] == (300, 200):
        assert ours[:, :5].max() == 0 and ours[:, -5:].max() == 0  # the bars are black


def test_an_openpi_frame_is_main_pys_rotate_then_resize_with_pad():
    frame = next(images())
    expected = image_tools.convert_to_uint8(image_tools.resize_with_pad(np.ascontiguousarray(frame[::-1, ::-1]), 224, 224))
    np.testing.assert_array_equal(OPENPI.prepare(frame, center_crop=False), expected)
    with pytest.raises(TypeError, match="frame must be uint8, got float32"):
        OPENPI.prepare(frame.astype(np.float32), center_crop=False)


def test_openvlas_protocol_is_what_the_episodes_always_did():
    frame = next(images())
    np.testing.assert_array_equal(OPENVLA.prepare(frame, True), preprocess_libero_frame(frame, center_crop=True))
    action = np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05, 0.8])
    np.testing.assert_array_equal(OPENVLA.env_action(action), postprocess_action(action))
    np.testing.assert_array_equal(OPENPI.env_action(action), action)  # openpi steps the chunk's action as it is
    assert OPENVLA.seed_for(7) == 0 and OPENPI.seed_for(7) == 7 and OPENPI.seed_for(3) == 3


def test_every_family_declares_a_known_protocol():
    from ttf_vla.policies import FAMILIES

    assert {f.name: f.libero for f in FAMILIES} == {"oft": "openvla", "pi0": "openpi", "pi05": "openpi", "openvla": "openvla"}
    assert all(protocol_named(f.libero) is PROTOCOLS[f.libero] for f in FAMILIES)
    with pytest.raises(ValueError, match="no LIBERO protocol named 'lerobot'; the protocols: openvla, openpi"):
        protocol_named("lerobot")
    from ttf_vla.envs.protocols import LiberoProtocol

    with pytest.raises(ValueError, match="LIBERO protocol 'x': image 'tf' is none of openvla, openpi"):
        LiberoProtocol("x", env_seed=0, image="tf", center_crop=False, proprio_dtype="float64", action="raw")


def test_the_state_is_openpis_in_float64_and_ofts_is_its_float32():
    """openpi's main.py: eef pos, robosuite's quat2axisangle (w clipped to [-1, 1]; zeros only where
    sqrt(1 - w^2) is 0 by math.isclose, i.e. exactly), gripper qpos. Ours zeroes by np.isclose (atol 1e-8), but
    in float64 the smallest sqrt(1 - w^2) that is not 0 is 1.5e-8: the same values everywhere."""
    import math

    from ttf_vla.envs.libero import proprio

    rng = np.random.default_rng(1)
    quats = [q / np.linalg.norm(q) for q in rng.normal(size=(20, 4))]
    quats += [np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, np.nextafter(1.0, 0)]),
              np.array([0.0, 0.0, 1e-9, -1.0 - 1e-12])]
    for quat in quats:
        obs = {"robot0_eef_pos": rng.normal(size=3), "robot0_eef_quat": quat.copy(), "robot0_gripper_qpos": rng.normal(0, 0.04, 2)}
        w = min(max(quat[3], -1.0), 1.0)
        den = np.sqrt(1.0 - w * w)
        axis_angle = np.zeros(3) if math.isclose(den, 0.0) else quat[:3] * 2.0 * math.acos(w) / den
        expected = np.concatenate([obs["robot0_eef_pos"], axis_angle, obs["robot0_gripper_qpos"]])
        np.testing.assert_array_equal(proprio(obs, np.float64), expected)
        assert proprio(obs).dtype == np.float32
        np.testing.assert_array_equal(proprio(obs), expected.astype(np.float32))
