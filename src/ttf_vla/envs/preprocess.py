"""OpenVLA's LIBERO observation and action processing, in numpy and PIL only.

OpenVLA (and the TTF reference built on it) prepares every LIBERO frame with TensorFlow:

1. ``agentview_image[::-1, ::-1]`` (the renderer's image is upside down),
2. ``tf.image.encode_jpeg`` (quality 95, 4:2:0 chroma) and ``tf.io.decode_image``,
   as the RLDS dataset builder did for the training data,
3. ``tf.image.resize(method="lanczos3", antialias=True)`` to 224x224, then round, clip, uint8,
4. for the fine-tuned LIBERO checkpoints, a centre crop of area 0.9 resized back to 224x224 with
   ``tf.image.crop_and_resize`` (bilinear) on the image converted to float in [0, 1], and the
   conversion back to uint8 with ``tf.image.convert_image_dtype(saturate=True)``.

Steps 3 and 4 are re-implemented here in float32 numpy following TensorFlow's CPU kernels
operation by operation (``ScaleAndTranslate`` with the Lanczos-3 kernel, ``CropAndResize``, the
dtype conversions); on real LIBERO frames they give TensorFlow's uint8 output exactly. Step 2
encodes with PIL, whose libjpeg-turbo settings reproduce ``encode_jpeg``; TensorFlow *decodes* with
libjpeg's fast integer IDCT (``JDCT_IFAST``) and fancy chroma upsampling, which PIL cannot select,
so decoding uses the optional ``simplejpeg`` package when present (bit-exact) and PIL's accurate
IDCT otherwise (about 1 grey level mean difference). Measured figures:
``docs/libero-preprocessing.md``.

The action side: OpenVLA predicts the gripper in [0, 1] (1 = open); LIBERO expects -1 = open,
+1 = close. :func:`postprocess_action` maps it to [-1, 1], binarises it with ``sign`` and flips it.
"""

from __future__ import annotations

import io
import math
import warnings
from functools import lru_cache

import numpy as np
from PIL import Image

__all__ = [
    "IMAGE_SIZE",
    "JPEG_QUALITY",
    "CROP_SCALE",
    "rotate_180",
    "jpeg_roundtrip",
    "jpeg_decoder",
    "lanczos3_weights",
    "resize_lanczos3",
    "to_float_image",
    "to_uint8_image",
    "center_crop_box",
    "crop_and_resize",
    "center_crop_resize",
    "preprocess_libero_frame",
    "prepare_deploy_image",
    "postprocess_action",
]

IMAGE_SIZE = 224
"""Input resolution of OpenVLA's vision backbone."""

JPEG_QUALITY = 95
"""``tf.image.encode_jpeg``'s default quality."""

CROP_SCALE = 0.9
"""Area fraction of the centre crop used with the fine-tuned LIBERO checkpoints."""

_F32 = np.float32


def _check_image(img: np.ndarray, name: str = "image") -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"{name} must be HxWxC with C in (1, 3, 4), got shape {img.shape}")
    return img


def _check_uint8(img: np.ndarray, name: str = "image") -> np.ndarray:
    img = _check_image(img, name)
    if img.dtype != np.uint8:
        raise TypeError(f"{name} must be uint8, got {img.dtype}")
    return img


# --------------------------------------------------------------------------- rotation, JPEG


def rotate_180(img: np.ndarray) -> np.ndarray:
    """Rotate an HxWxC image by 180 degrees (``img[::-1, ::-1]``), as a contiguous copy."""
    img = _check_image(img)
    return np.ascontiguousarray(img[::-1, ::-1])


def _have_simplejpeg() -> bool:
    try:
        import simplejpeg  # noqa: F401
    except ImportError:
        return False
    return True


_warned_fallback = False


def jpeg_decoder() -> str:
    """The decoder ``jpeg_roundtrip(decoder="auto")`` uses here: ``"simplejpeg"`` or ``"pil"``."""
    return "simplejpeg" if _have_simplejpeg() else "pil"


def jpeg_roundtrip(img: np.ndarray, quality: int = JPEG_QUALITY, decoder: str = "auto") -> np.ndarray:
    """Encode an HxWx3 uint8 image as JPEG like ``tf.image.encode_jpeg`` and decode it like
    ``tf.io.decode_image``.

    Encoding (PIL, libjpeg-turbo): quality 95, 4:2:0 chroma, baseline, standard Huffman tables,
    accurate integer forward DCT: TensorFlow's defaults (its decoded output is reproduced exactly).

    Decoding: TensorFlow uses libjpeg's *fast* integer IDCT (``JDCT_IFAST``) with fancy chroma
    upsampling. ``decoder="simplejpeg"`` does the same (``fastdct=True, fastupsample=False``) and
    matches TensorFlow bit for bit; ``decoder="pil"`` uses the accurate IDCT, which PIL cannot
    change (about 1.1 grey levels mean difference, up to ~15); ``"auto"`` (default) takes
    simplejpeg when it is installed and otherwise warns once and uses PIL.
    """
    global _warned_fallback
    img = _check_uint8(img)
    if img.shape[2] != 3:
        raise ValueError(f"jpeg_roundtrip expects 3 channels, got {img.shape[2]}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality must be in [1, 100], got {quality}")
    if decoder not in ("auto", "simplejpeg", "pil"):
        raise ValueError(f"decoder must be 'auto', 'simplejpeg' or 'pil', got {decoder!r}")
    if decoder == "auto":
        decoder = jpeg_decoder()
        if decoder == "pil" and not _warned_fallback:
            _warned_fallback = True
            warnings.warn(
                "simplejpeg is not installed: decoding JPEG with PIL's accurate IDCT, which differs "
                "from TensorFlow's fast IDCT by ~1 grey level on average (pip install simplejpeg)",
                RuntimeWarning,
                stacklevel=2,
            )
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(
        buf, format="JPEG", quality=int(quality), subsampling="4:2:0", optimize=False, progressive=False
    )
    data = buf.getvalue()
    if decoder == "simplejpeg":
        import simplejpeg

        out = simplejpeg.decode_jpeg(data, colorspace="RGB", fastdct=True, fastupsample=False)
        return np.ascontiguousarray(out, dtype=np.uint8)
    with Image.open(io.BytesIO(data)) as decoded:
        out = np.asarray(decoded.convert("RGB"), dtype=np.uint8)
    return np.array(out, copy=True)


# --------------------------------------------------------------------------- Lanczos-3 resize

# TensorFlow's sampling_kernels.h: constexpr float kPI = 3.14159265359.
_K_PI = _F32(3.14159265359)
_LANCZOS_RADIUS = _F32(3.0)


def _load_sinf():
    # TensorFlow's kernel calls the C library's sinf(); glibc's is not always correctly rounded,
    # and using it makes the Lanczos weights identical to TensorFlow's (checked on 256 -> 224).
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("m") or "libm.so.6"
        libm = ctypes.CDLL(name)
        fn = libm.sinf
        fn.restype = ctypes.c_float
        fn.argtypes = [ctypes.c_float]
        if abs(fn(1.0) - math.sin(1.0)) > 1e-6:  # pragma: no cover - a broken binding
            raise OSError("sinf sanity check failed")
        return lambda v: _F32(fn(float(v)))
    except (OSError, AttributeError, TypeError):  # pragma: no cover - no C math library found
        return lambda v: _F32(math.sin(float(v)))


_sinf = _load_sinf()


def _lanczos3(x: np.float32) -> np.float32:
    """TensorFlow's LanczosKernelFunc(radius=3) evaluated in float32."""
    x = _F32(abs(x))
    if x > _LANCZOS_RADIUS:
        return _F32(0.0)
    if x <= _F32(1e-3):
        return _F32(1.0)
    s1 = _sinf(_K_PI * x)
    s2 = _sinf((_K_PI * x) / _LANCZOS_RADIUS)
    num = (_LANCZOS_RADIUS * s1) * s2
    den = ((_K_PI * _K_PI) * x) * x
    return _F32(num / den)


@lru_cache(maxsize=32)
def _lanczos3_spans(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    # Mirrors ComputeSpansCore in tensorflow/core/kernels/image/scale_and_translate_op.cc with
    # scale = float(out) / float(in), translation 0 and antialias=True.
    scale = _F32(out_size) / _F32(in_size)
    inv_scale = _F32(1.0 / float(scale))
    inv_translate = _F32(-inv_scale * _F32(0.0))
    kernel_scale = max(inv_scale, _F32(1.0))
    span_size = min(2 * int(math.ceil(float(_LANCZOS_RADIUS * kernel_scale))) + 1, in_size)
    one_over_kernel_scale = _F32(1.0) / kernel_scale
    reach = _F32(_LANCZOS_RADIUS * kernel_scale)
    starts = np.zeros(out_size, dtype=np.int64)
    weights = np.zeros((out_size, span_size), dtype=np.float32)
    for x in range(out_size):
        col_f = _F32(x) + _F32(0.5)
        sample_f = _F32(col_f * inv_scale) + inv_translate
        if sample_f < 0 or sample_f > in_size:
            continue  # empty span: the output is 0 there
        start = int(math.ceil(float(_F32(sample_f - reach) - _F32(0.5))))
        end = int(math.floor(float(_F32(sample_f + reach) - _F32(0.5))))
        start = min(max(start, 0), in_size - 1)
        end = min(max(end, 0), in_size - 1) + 1
        taps = []
        total = _F32(0.0)
        for source in range(start, end):
            pos = _F32(_F32(source) + _F32(0.5)) - sample_f
            w = _lanczos3(_F32(abs(_F32(pos * one_over_kernel_scale))))
            total = _F32(total + w)
            taps.append(w)
        if abs(total) >= 1000.0 * float(np.finfo(np.float32).tiny):
            inv_total = _F32(1.0) / total
            weights[x, : len(taps)] = [_F32(w * inv_total) for w in taps]
        starts[x] = start
    starts.setflags(write=False)
    weights.setflags(write=False)
    return starts, weights


def lanczos3_weights(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-output-pixel first input index and tap weights of TF's antialiased Lanczos-3 resize.

    Returns ``(starts [out], weights [out, span])`` (read-only, cached); output pixel ``i`` is
    ``sum_k weights[i, k] * input[starts[i] + k]`` over the taps inside the input.
    """
    if in_size < 1 or out_size < 1:
        raise ValueError(f"sizes must be positive, got {in_size} -> {out_size}")
    return _lanczos3_spans(int(in_size), int(out_size))


def _gather_axis(data: np.ndarray, axis: int, starts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    # TF's GatherRows / GatherColumns: out = 0; out += w_k * in_k for each tap in order, in float32.
    n_in = data.shape[axis]
    data = np.moveaxis(data, axis, 0)
    out = np.zeros((len(starts),) + data.shape[1:], dtype=np.float32)
    bshape = (len(starts),) + (1,) * (data.ndim - 1)
    for k in range(weights.shape[1]):
        idx = starts + k
        valid = idx < n_in
        if not valid.any():
            break
        w = np.where(valid, weights[:, k], _F32(0.0)).astype(np.float32).reshape(bshape)
        out += w * data[np.minimum(idx, n_in - 1)]
    return np.moveaxis(out, 0, axis)


def resize_lanczos3(img: np.ndarray, size: int | tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """Resize like ``tf.image.resize(img, size, "lanczos3", antialias=True)`` + round/clip/uint8.

    A float32 re-implementation of TensorFlow's ``ScaleAndTranslate`` kernel: rows first, then columns,
    float32 accumulation in TensorFlow's order; the result is rounded half to even like ``tf.round``.
    """
    img = _check_uint8(img)
    out_h, out_w = (size, size) if isinstance(size, (int, np.integer)) else (int(size[0]), int(size[1]))
    if out_h < 1 or out_w < 1:
        raise ValueError(f"size must be positive, got {size}")
    h, w = img.shape[:2]
    row_starts, row_weights = lanczos3_weights(h, out_h)
    col_starts, col_weights = lanczos3_weights(w, out_w)
    data = img.astype(np.float32)
    data = _gather_axis(data, 0, row_starts, row_weights)
    data = _gather_axis(data, 1, col_starts, col_weights)
    return np.clip(np.rint(data), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- dtype conversion


def to_float_image(img: np.ndarray) -> np.ndarray:
    """``tf.image.convert_image_dtype(uint8 -> float32)``: ``float32(x) * float32(1/255)``."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise TypeError(f"expected uint8, got {img.dtype}")
    return img.astype(np.float32) * _F32(1.0 / 255.0)


def to_uint8_image(img: np.ndarray) -> np.ndarray:
    """``tf.image.convert_image_dtype(float -> uint8, saturate=True)``.

    TensorFlow multiplies by ``255 + 0.5`` (in the input's float type), clips to [0, 255]
    (``saturate_cast``) and casts, which truncates toward zero. So ``x`` maps to
    ``floor(255.5 * x)``: 0.5 -> 127, 1.0 -> 255, and values within 1/511 above k/255 already
    round up to k.
    """
    img = np.asarray(img)
    if not np.issubdtype(img.dtype, np.floating):
        raise TypeError(f"expected a float image, got {img.dtype}")
    scaled = img * img.dtype.type(255.5)
    return np.clip(scaled, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- centre crop


def center_crop_box(crop_scale: float = CROP_SCALE) -> np.ndarray:
    """Normalised box ``[y1, x1, y2, x2]`` (float32) of OpenVLA's centre crop of area ``crop_scale``.

    Side ``s = clip(sqrt(crop_scale), 0, 1)``, offset ``o = (1 - s) / 2``; computed in float32 like
    the reference (``tf.sqrt`` of a float32 constant).
    """
    if not crop_scale > 0:
        raise ValueError(f"crop_scale must be positive, got {crop_scale}")
    side = np.clip(np.sqrt(_F32(crop_scale)), _F32(0.0), _F32(1.0)).astype(np.float32)
    off = (_F32(1.0) - side) / _F32(2.0)
    return np.array([off, off, off + side, off + side], dtype=np.float32)


def _crop_coords(lo: np.float32, hi: np.float32, in_size: int, out_size: int) -> np.ndarray:
    # in = lo * (in - 1) + i * (hi - lo) * (in - 1) / (out - 1), in float32 as in CropAndResize.
    if out_size > 1:
        step = _F32(_F32(_F32(hi - lo) * _F32(in_size - 1)) / _F32(out_size - 1))
        i = np.arange(out_size, dtype=np.float32)
        return (_F32(lo * _F32(in_size - 1)) + i * step).astype(np.float32)
    return np.array([0.5 * (float(lo) + float(hi)) * (in_size - 1)], dtype=np.float32)


def crop_and_resize(
    image: np.ndarray,
    box: np.ndarray | tuple[float, float, float, float],
    size: int | tuple[int, int],
    extrapolation_value: float = 0.0,
) -> np.ndarray:
    """``tf.image.crop_and_resize`` for one HxWxC image and one box, bilinear, float32 output.

    ``box = [y1, x1, y2, x2]`` in normalised coordinates (0 = first pixel centre, 1 = last).
    Output row ``i`` samples ``y = y1 (H-1) + i (y2-y1)(H-1)/(out_h-1)`` (the box centre when
    ``out_h == 1``), likewise for columns; samples outside ``[0, H-1]`` get
    ``extrapolation_value``; otherwise bilinear between the floor and ceil neighbours:
    ``top = tl + (tr-tl) dx``, ``bottom = bl + (br-bl) dx``, ``out = top + (bottom-top) dy``.
    """
    image = _check_image(image)
    h, w = image.shape[:2]
    out_h, out_w = (size, size) if isinstance(size, (int, np.integer)) else (int(size[0]), int(size[1]))
    if out_h < 1 or out_w < 1:
        raise ValueError(f"size must be positive, got {size}")
    y1, x1, y2, x2 = (np.asarray(box, dtype=np.float32).reshape(4)).tolist()
    y1, x1, y2, x2 = _F32(y1), _F32(x1), _F32(y2), _F32(x2)
    data = image.astype(np.float32, copy=False)

    in_y = _crop_coords(y1, y2, h, out_h)
    in_x = _crop_coords(x1, x2, w, out_w)
    valid_y = (in_y >= 0) & (in_y <= h - 1)
    valid_x = (in_x >= 0) & (in_x <= w - 1)
    yc = np.where(valid_y, in_y, _F32(0.0))
    xc = np.where(valid_x, in_x, _F32(0.0))
    top = np.floor(yc).astype(np.int64)
    bottom = np.ceil(yc).astype(np.int64)
    left = np.floor(xc).astype(np.int64)
    right = np.ceil(xc).astype(np.int64)
    dy = (yc - top.astype(np.float32)).astype(np.float32)[:, None, None]
    dx = (xc - left.astype(np.float32)).astype(np.float32)[None, :, None]

    tl = data[top][:, left]
    tr = data[top][:, right]
    bl = data[bottom][:, left]
    br = data[bottom][:, right]
    top_row = tl + (tr - tl) * dx
    bottom_row = bl + (br - bl) * dx
    out = (top_row + (bottom_row - top_row) * dy).astype(np.float32)
    mask = valid_y[:, None] & valid_x[None, :]
    if not mask.all():
        out[~mask] = _F32(extrapolation_value)
    return out


def center_crop_resize(img: np.ndarray, crop_scale: float = CROP_SCALE, size: int = IMAGE_SIZE) -> np.ndarray:
    """OpenVLA's centre crop on a uint8 image: to float, crop_and_resize, clip [0, 1], to uint8."""
    img = _check_uint8(img)
    out = crop_and_resize(to_float_image(img), center_crop_box(crop_scale), size)
    return to_uint8_image(np.clip(out, _F32(0.0), _F32(1.0)))


# --------------------------------------------------------------------------- full pipeline


def preprocess_libero_frame(agentview_image: np.ndarray, center_crop: bool, size: int = IMAGE_SIZE) -> np.ndarray:
    """Rendered ``agentview_image`` -> the HxWx3 uint8 image OpenVLA's processor receives.

    Rotation by 180 degrees, JPEG round trip, Lanczos-3 resize to ``size``, and with
    ``center_crop`` (the fine-tuned LIBERO checkpoints) the 0.9-area centre crop back to ``size``.
    """
    img = _check_uint8(agentview_image, "agentview_image")
    if img.shape[2] != 3:
        raise ValueError(f"agentview_image must have 3 channels, got {img.shape[2]}")
    img = rotate_180(img)
    img = jpeg_roundtrip(img)
    img = resize_lanczos3(img, size)
    if center_crop:
        img = center_crop_resize(img, CROP_SCALE, size)
    return img


def prepare_deploy_image(image: np.ndarray, center_crop: bool = True, size: int = IMAGE_SIZE) -> np.ndarray:
    """A camera image as a robot sends it -> what OpenVLA-OFT's deploy server hands its image processor.

    OFT's ``prepare_images_for_vla``, per camera: unless the image is already ``size`` x ``size``, the
    JPEG round trip and Lanczos-3 resize of :func:`preprocess_libero_frame`; then with ``center_crop``
    (the deploy default) the 0.9-area centre crop. No rotation: the robot sends upright frames (OFT's
    LIBERO client rotates the render before it sends it). So a rotated 256x256 render gives exactly
    ``preprocess_libero_frame(render, center_crop)``.
    """
    img = _check_uint8(image, "image")
    if img.shape[2] != 3:
        raise ValueError(f"image must have 3 channels, got {img.shape[2]}")
    if img.shape[:2] != (size, size):
        img = resize_lanczos3(jpeg_roundtrip(img), size)
    if center_crop:
        img = center_crop_resize(img, CROP_SCALE, size)
    return img


def postprocess_action(action7: np.ndarray) -> np.ndarray:
    """OpenVLA action -> LIBERO action: gripper ``g -> -sign(2 g - 1)``; dims 0-5 unchanged.

    Accepts shape ``(..., 7)``; returns a new float array (the input is not modified). A gripper
    of exactly 0.5 gives 0 (``sign(0) = 0``), as in the reference.
    """
    arr = np.asarray(action7)
    dtype = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.float64
    out = np.array(arr, dtype=dtype, copy=True)
    if out.ndim == 0 or out.shape[-1] != 7:
        raise ValueError(f"action must have 7 values in its last axis, got shape {out.shape}")
    g = out[..., -1] * 2 - 1
    g = np.sign(g)
    out[..., -1] = -g + 0.0  # + 0.0 turns -0.0 into 0.0
    return out


def policy_action(libero_action7: np.ndarray) -> np.ndarray:
    """LIBERO action -> the OpenVLA action that `postprocess_action` maps back to it (for training).

    The gripper -1 (open) becomes 1 and +1 (close) becomes 0, OpenVLA's convention; dims 0-5 unchanged.
    """
    arr = np.array(libero_action7, dtype=np.float64, copy=True)
    if arr.ndim == 0 or arr.shape[-1] != 7:
        raise ValueError(f"action must have 7 values in its last axis, got shape {arr.shape}")
    arr[..., -1] = (arr[..., -1] < 0).astype(np.float64)
    return arr
