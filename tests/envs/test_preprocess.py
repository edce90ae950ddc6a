"""OpenVLA's LIBERO frame pipeline in numpy/PIL, checked by hand and against TensorFlow outputs.

The TensorFlow reference values below were produced once with tensorflow-cpu 2.22 (the original
OpenVLA code path: encode_jpeg/decode_image, resize lanczos3 antialias, crop_and_resize,
convert_image_dtype) on the deterministic pattern of ``_pattern``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import warnings

import numpy as np
import pytest
from PIL import Image

from ttf_vla.envs import preprocess as P

HAVE_SIMPLEJPEG = importlib.util.find_spec("simplejpeg") is not None


def _pattern(h: int, w: int) -> np.ndarray:
    y, x, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    v = (x * 3 + y * 5 + c * 40 + ((x // 32 + y // 24) % 2) * 90 + (x * y) % 7 * 9) % 256
    return v.astype(np.uint8)


def _smooth(h: int = 64, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (h + w - 2)], axis=-1)
    return img.astype(np.uint8)


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


# --------------------------------------------------------------------------- rotation


def test_rotate_180_hand_made():
    img = np.zeros((2, 3, 3), dtype=np.uint8)
    img[0, 0] = [1, 2, 3]  # top left
    img[0, 2] = [4, 5, 6]  # top right
    img[1, 0] = [7, 8, 9]  # bottom left
    out = P.rotate_180(img)
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    assert out[1, 2].tolist() == [1, 2, 3]  # top left -> bottom right
    assert out[1, 0].tolist() == [4, 5, 6]  # top right -> bottom left
    assert out[0, 2].tolist() == [7, 8, 9]  # bottom left -> top right
    assert out.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(P.rotate_180(out), img)
    np.testing.assert_array_equal(out, img[::-1, ::-1])


def test_rotate_rejects_bad_shape():
    with pytest.raises(ValueError):
        P.rotate_180(np.zeros((4, 4), dtype=np.uint8))


# --------------------------------------------------------------------------- JPEG


@pytest.mark.parametrize("decoder", ["pil", "simplejpeg"])
def test_jpeg_roundtrip_shape_dtype_close(decoder):
    if decoder == "simplejpeg" and not HAVE_SIMPLEJPEG:
        pytest.skip("simplejpeg not installed")
    img = _smooth()
    out = P.jpeg_roundtrip(img, decoder=decoder)
    assert out.shape == img.shape and out.dtype == np.uint8
    diff = np.abs(out.astype(int) - img.astype(int))
    assert diff.mean() < 2.0 and diff.max() < 20
    assert not np.shares_memory(out, img)


@pytest.mark.skipif(not HAVE_SIMPLEJPEG, reason="simplejpeg not installed")
def test_jpeg_decoders_differ_slightly():
    img = _pattern(64, 64)
    a = P.jpeg_roundtrip(img, decoder="pil")
    b = P.jpeg_roundtrip(img, decoder="simplejpeg")
    assert P.jpeg_decoder() == "simplejpeg"
    np.testing.assert_array_equal(P.jpeg_roundtrip(img), b)
    assert 0 < np.abs(a.astype(int) - b.astype(int)).mean() < 3


def test_jpeg_rejects_bad_input():
    with pytest.raises(TypeError):
        P.jpeg_roundtrip(np.zeros((8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError):
        P.jpeg_roundtrip(np.zeros((8, 8, 3), dtype=np.uint8), decoder="tf")


# --------------------------------------------------------------------------- Lanczos-3 resize


def test_lanczos_weights_normalised_and_cached():
    starts, weights = P.lanczos3_weights(256, 224)
    assert starts.shape == (224,) and weights.shape == (224, 9)  # 2 * ceil(3 * 256/224) + 1 taps
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    assert P.lanczos3_weights(256, 224)[1] is weights
    assert starts[0] == 0 and starts[-1] + weights.shape[1] >= 255


def test_resize_constant_and_shape():
    img = np.full((256, 256, 3), 100, dtype=np.uint8)
    out = P.resize_lanczos3(img, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert (out == 100).all()
    assert P.resize_lanczos3(img, (100, 50)).shape == (100, 50, 3)


def test_resize_matches_tensorflow_small():
    expected_channel0 = [
        [1, 5, 8, 14, 21, 24, 22, 25, 29, 34, 41, 45, 43, 45],
        [7, 21, 42, 49, 56, 80, 33, 39, 60, 71, 73, 102, 60, 57],
        [13, 44, 68, 54, 38, 66, 38, 59, 89, 77, 59, 84, 64, 73],
        [21, 54, 56, 60, 63, 68, 42, 72, 77, 80, 83, 90, 65, 88],
        [30, 63, 43, 65, 86, 69, 46, 84, 64, 83, 106, 95, 65, 104],
        [36, 89, 72, 72, 71, 57, 52, 107, 97, 91, 94, 80, 70, 122],
        [36, 45, 47, 49, 51, 54, 56, 65, 68, 70, 71, 75, 76, 85],
        [41, 53, 70, 81, 91, 112, 67, 70, 89, 102, 109, 134, 94, 89],
        [47, 76, 103, 89, 74, 104, 73, 91, 123, 113, 93, 123, 99, 106],
        [55, 90, 93, 94, 94, 101, 77, 106, 115, 114, 115, 122, 100, 121],
        [64, 94, 78, 99, 119, 106, 81, 116, 98, 118, 138, 132, 100, 136],
        [70, 125, 105, 108, 111, 94, 86, 143, 130, 126, 134, 117, 105, 157],
        [71, 85, 87, 85, 83, 86, 90, 105, 108, 107, 104, 107, 110, 125],
        [75, 84, 98, 111, 124, 140, 101, 102, 117, 131, 143, 162, 127, 121],
    ]
    out = P.resize_lanczos3(_pattern(16, 16), 14)
    assert out[:, :, 0].tolist() == expected_channel0


def test_resize_matches_tensorflow_libero_size():
    out = P.resize_lanczos3(_pattern(256, 256), 224)
    assert out[100, 100].tolist() == [0, 70, 110]
    assert int(out.astype(np.int64).sum()) == 19186218
    assert _sha(out) == "9a9f8b5c0ce2f0d92521458990893428abe004326228e002fc9a910385d1453e"


def test_resize_is_close_to_pils_lanczos():
    # Both are antialiased Lanczos-3; PIL's fixed-point weights and uint8 pass between rows and columns
    # put it within one grey level of TensorFlow's float32 kernel.
    img = _smooth(256, 256)
    ours = P.resize_lanczos3(img, 224)
    pil = np.asarray(Image.fromarray(img).resize((224, 224), Image.Resampling.LANCZOS))
    assert ours.shape == pil.shape and ours.dtype == np.uint8
    assert np.abs(ours.astype(int) - pil.astype(int)).max() <= 1


# --------------------------------------------------------------------------- dtype conversion


def test_to_uint8_is_255_5_then_truncate():
    vals = np.array(
        [0.0, 0.5, 1 / 255, 0.999 / 255, 127.4 / 255, 127.5 / 255, 127.6 / 255, 0.998, 0.999, 1.0, 1.2, -0.1],
        dtype=np.float32,
    )
    # the outputs of tf.image.convert_image_dtype(vals, tf.uint8, saturate=True)
    assert P.to_uint8_image(vals).tolist() == [0, 127, 1, 1, 127, 127, 127, 254, 255, 255, 255, 0]
    # floor(255.5 x): 2.2/255.5 -> 2, just below 3/255.5 -> 2, 3/255.5 -> 3
    x = np.array([2.2 / 255.5, np.nextafter(np.float32(3 / 255.5), np.float32(0)), 3.0001 / 255.5], np.float32)
    assert P.to_uint8_image(x).tolist() == [2, 2, 3]


def test_to_float_image():
    out = P.to_float_image(np.array([0, 1, 128, 255], dtype=np.uint8))
    assert out.dtype == np.float32
    assert out[0] == 0 and out[3] == np.float32(1.0)
    assert out[1] == np.float32(1) * np.float32(1 / 255)
    # the round trip float -> uint8 -> float -> uint8 is the identity on uint8
    u = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(P.to_uint8_image(P.to_float_image(u)), u)


# --------------------------------------------------------------------------- crop_and_resize


def test_center_crop_box():
    box = P.center_crop_box(0.9)
    assert box.dtype == np.float32
    s = np.sqrt(0.9)
    o = (1 - s) / 2
    np.testing.assert_allclose(box, [o, o, o + s, o + s], atol=1e-7)
    assert box.tolist() == [0.025658369064331055, 0.025658369064331055, 0.974341630935669, 0.974341630935669]
    np.testing.assert_array_equal(P.center_crop_box(1.0), [0, 0, 1, 1])
    np.testing.assert_array_equal(P.center_crop_box(4.0), [0, 0, 1, 1])  # side clipped to 1


def _tiny() -> np.ndarray:
    img = (10 * np.arange(4)[:, None] + np.arange(4)[None, :]).astype(np.float32)
    img[1, 1] = 100
    return img[:, :, None]


def test_crop_and_resize_hand_computed():
    # box rows 0.25..0.75 of a 4x4 image: in_y = 0.75 + i * 0.75 = 0.75, 1.5, 2.25; in_x = 0, 1.5, 3
    out = P.crop_and_resize(_tiny(), [0.25, 0.0, 0.75, 1.0], 3)
    assert out.shape == (3, 3, 1) and out.dtype == np.float32
    # (0.75, 1.5): tl=img[0,1]=1, tr=img[0,2]=2, bl=img[1,1]=100, br=img[1,2]=12
    # top = 1.5, bottom = 56, out = 1.5 + 54.5 * 0.75 = 42.375
    assert out[0, 1, 0] == pytest.approx(42.375)
    # (1.5, 1.5): top = 100 + (12 - 100) * 0.5 = 56, bottom = 21.5, out = 38.75
    assert out[1, 1, 0] == pytest.approx(38.75)
    # tf.image.crop_and_resize gives exactly these
    expected = [[7.5, 42.375, 10.5], [15.0, 38.75, 18.0], [22.5, 24.0, 25.5]]
    assert out[:, :, 0].tolist() == expected


def test_crop_and_resize_extrapolates_outside():
    out = P.crop_and_resize(_tiny(), [0.5, 0.0, 1.5, 1.0], (3, 3), extrapolation_value=-1.0)
    assert out[:, :, 0].tolist() == [[15.0, 38.75, 18.0], [30.0, 31.5, 33.0], [-1.0, -1.0, -1.0]]


def test_crop_and_resize_identity_box():
    img = np.random.default_rng(0).random((5, 6, 3), dtype=np.float32)
    np.testing.assert_array_equal(P.crop_and_resize(img, [0, 0, 1, 1], (5, 6)), img)


def test_center_crop_resize_matches_tensorflow():
    resized = P.resize_lanczos3(_pattern(256, 256), 224)
    out = P.center_crop_resize(resized)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert out[100, 100].tolist() == [69, 61, 101]
    assert int(out.astype(np.int64).sum()) == 19146379
    assert _sha(out) == "8a53e8c0096219bd36908c9e925ea05cbba75cdaf9dd43bfa58dfa223036607e"


# --------------------------------------------------------------------------- full pipeline


def test_preprocess_shapes():
    frame = _pattern(256, 256)
    for crop in (False, True):
        out = P.preprocess_libero_frame(frame, center_crop=crop)
        assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert P.preprocess_libero_frame(frame, center_crop=True, size=112).shape == (112, 112, 3)
    with pytest.raises(TypeError):
        P.preprocess_libero_frame(frame.astype(np.float32), center_crop=True)


@pytest.mark.skipif(not HAVE_SIMPLEJPEG, reason="simplejpeg not installed (needed for TF-exact JPEG decoding)")
def test_preprocess_matches_tensorflow_end_to_end():
    frame = _pattern(256, 256)
    nocrop = P.preprocess_libero_frame(frame, center_crop=False)
    crop = P.preprocess_libero_frame(frame, center_crop=True)
    assert int(nocrop.astype(np.int64).sum()) == 19133697
    assert _sha(nocrop) == "90e730fd0009c3bb2bd910be804ea084375433e9ec41abe25ccde6759289e22f"
    assert int(crop.astype(np.int64).sum()) == 19092425
    assert _sha(crop) == "a6c4a72f22774b76b8b557b740b1b511dfde4c806bc55d0b3995834099598b59"


def test_deploy_preparation_of_an_upright_render_is_the_libero_harness_preprocessing():
    render = _pattern(256, 256)  # as the simulator renders it: upside down
    upright = P.rotate_180(render)  # what OFT's LIBERO client sends
    for crop in (False, True):
        np.testing.assert_array_equal(P.prepare_deploy_image(upright, center_crop=crop),
                                      P.preprocess_libero_frame(render, center_crop=crop))


def test_deploy_preparation_of_a_224_frame_skips_the_jpeg_and_resize():
    frame = _pattern(224, 224)
    np.testing.assert_array_equal(P.prepare_deploy_image(frame, center_crop=False), frame)  # untouched
    cropped = P.prepare_deploy_image(frame)  # the deploy default crops
    np.testing.assert_array_equal(cropped, P.center_crop_resize(frame))
    assert not np.array_equal(cropped, frame)
    assert P.prepare_deploy_image(_pattern(180, 320)).shape == (224, 224, 3)  # any size: resized, not refused
    with pytest.raises(ValueError, match="3 channels"):
        P.prepare_deploy_image(np.zeros((224, 224, 4), dtype=np.uint8))
    with pytest.raises(TypeError):
        P.prepare_deploy_image(frame.astype(np.float32))


# --------------------------------------------------------------------------- actions


@pytest.mark.parametrize("g, expected", [(0.0, 1.0), (0.3, 1.0), (0.5, 0.0), (1.0, -1.0)])
def test_gripper_mapping(g, expected):
    action = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, g])
    out = P.postprocess_action(action)
    assert out[-1] == expected
    assert not np.signbit(out[-1]) or expected < 0
    np.testing.assert_array_equal(out[:6], action[:6])
    assert action[-1] == g  # input untouched
    assert out is not action


def test_postprocess_action_batch_dtype_and_errors():
    batch = np.array([[0, 0, 0, 0, 0, 0, 0.9], [1, 1, 1, 1, 1, 1, 0.1]], dtype=np.float32)
    out = P.postprocess_action(batch)
    assert out.dtype == np.float32 and out[:, -1].tolist() == [-1.0, 1.0]
    assert P.postprocess_action([0, 0, 0, 0, 0, 0, 1]).dtype == np.float64
    with pytest.raises(ValueError):
        P.postprocess_action(np.zeros(6))


def test_auto_decoder_falls_back_to_pil_with_one_warning(monkeypatch):
    monkeypatch.setattr(P, "_have_simplejpeg", lambda: False)
    monkeypatch.setattr(P, "_warned_fallback", False)
    img = _smooth(32, 32)
    with pytest.warns(RuntimeWarning, match="simplejpeg"):
        out = P.jpeg_roundtrip(img)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one warning per process, not one per frame
        again = P.jpeg_roundtrip(img)
    np.testing.assert_array_equal(out, P.jpeg_roundtrip(img, decoder="pil"))
    np.testing.assert_array_equal(again, out)
    assert P.jpeg_decoder() == "pil"
