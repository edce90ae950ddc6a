"""Perturbations of what a policy sees, for robustness studies (`ttf-vla eval libero --perturb`).

Frame perturbations change the camera frame the policy receives, before the protocol's preprocessing;
the simulator is untouched. They are pure numpy and deterministic given (episode seed, step), so every
setting of a paired episode gets the same noise, the same occluders and the same stalled steps:

    noise:std=S                      i.i.d. Gaussian sensor noise, std S in [0, 1] intensity units
    flicker:amp=A                    a global brightness offset per frame, uniform in [-A, A]
    occlude:size=P,p=Q,frames=F      a square of side P (share of the frame side) in a random colour and
                                     place appears with probability Q per step and stays F frames
    stall:p=Q                        with probability Q the camera repeats the frame it delivered last
    jitter:px=N                      the frame is shifted by a random (dy, dx) in [-N, N] pixels (edges repeat)
    jpeg:q=Q                         a JPEG round trip at quality Q (lower is stronger)

Scene perturbations change the simulated scene at reset, through MuJoCo's model (`apply_scene`):

    light:scale=X                    every light's ambient, diffuse and specular colour (and the headlight's)
                                     scaled by X
    camera:dx=..,dy=..,dz=..         the policy's camera moved by (dx, dy, dz) metres in its parent's frame
    texture:srgb=P,gain=G,marked=M   each texture of the scene, independently: with probability P read as sRGB
                                     (decoded to linear, as OpenGL samples an sRGB texture), its colour channels
                                     scaled by gains drawn in [1 - G, 1 + G] (both drawn from the episode's seed);
                                     marked=1 reads as sRGB the textures whose PNG carries an sRGB chunk, as
                                     MuJoCo >= 3.3.3 does: its renderer drift, under 3.3.2 (docs/simulator.md)

A label's canonical form lists every key of its kind in the order above, defaults filled in
(`occlude:size=0.25` -> `occlude:size=0.25,p=0.05,frames=10`): episode lines, resume and the report key on it.
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from ..settings.labels import split_label_list, split_overrides


@dataclass(frozen=True)
class _Param:
    type: type
    default: float | int | None  # None: required
    low: float
    high: float
    low_inclusive: bool = False  # whether `low` itself is accepted


@dataclass(frozen=True)
class _Kind:
    scene: bool
    params: dict[str, _Param]
    strength: str  # the key a plot against "strength" uses (jpeg: q, where lower is stronger)
    meaning: str
    neutral: float = 0.0  # the strength that perturbs nothing (where a plot puts the unperturbed arm)


_UNIT = _Param(float, None, 0.0, 1.0)
KINDS: dict[str, _Kind] = {
    "noise": _Kind(False, {"std": _UNIT}, "std", "Gaussian noise std in [0, 1] units"),
    "flicker": _Kind(False, {"amp": _UNIT}, "amp", "brightness offset amplitude in [0, 1] units"),
    "occlude": _Kind(
        False,
        {"size": _Param(float, 0.25, 0.0, 1.0), "p": _Param(float, 0.05, 0.0, 1.0), "frames": _Param(int, 10, 1, 10_000, True)},
        "size",
        "occluder side (share of the frame), appearance probability per step, frames it stays",
    ),
    "stall": _Kind(False, {"p": _UNIT}, "p", "probability that a frame repeats the last one"),
    "jitter": _Kind(False, {"px": _Param(int, None, 1, 64, True)}, "px", "largest shift in pixels"),
    "jpeg": _Kind(False, {"q": _Param(int, None, 1, 100, True)}, "q", "JPEG quality (lower is stronger)", 100.0),
    "light": _Kind(True, {"scale": _Param(float, None, 0.0, 10.0)}, "scale", "factor on every light's colour", 1.0),
    "camera": _Kind(
        True,
        {axis: _Param(float, 0.0, -0.5, 0.5, True) for axis in ("dx", "dy", "dz")},
        "distance",
        "camera offset in metres",
    ),
    "texture": _Kind(
        True,
        {"srgb": _Param(float, 0.0, 0.0, 1.0, True), "gain": _Param(float, 0.0, 0.0, 0.9, True),
         "marked": _Param(int, 0, 0, 1, True)},
        "srgb",
        "per-texture probability of an sRGB reading, per-channel gain range, 1: PNGs marked sRGB read so",
    ),
}


@dataclass(frozen=True)
class Perturbation:
    kind: str
    params: tuple[tuple[str, float | int], ...]  # every key of the kind, in its order

    def __getitem__(self, key: str) -> float | int:
        return dict(self.params)[key]

    @property
    def label(self) -> str:
        return f"{self.kind}:" + ",".join(f"{key}={_format(value)}" for key, value in self.params)

    @property
    def scene(self) -> bool:
        return KINDS[self.kind].scene

    @property
    def strength(self) -> float:
        """The kind's strength axis: its main key's value (camera: the offset's length in metres; texture: srgb,
        or 1 with marked=1)."""
        if self.kind == "camera":
            return math.sqrt(sum(float(v) ** 2 for _, v in self.params))
        if self.kind == "texture":  # marked=1 reads its textures as sRGB for sure: 1 on the srgb axis
            return max(float(self["srgb"]), float(self["marked"]))
        return float(self[KINDS[self.kind].strength])


def _format(value: float | int) -> str:
    if isinstance(value, int):
        return str(value)
    short = f"{value:g}"
    return short if float(short) == value else repr(value)


def _accepted() -> str:
    return "; ".join(f"{name}:{','.join(f'{k}=..' for k in kind.params)} ({kind.meaning})" for name, kind in KINDS.items())


def parse_perturbation(label: str) -> Perturbation:
    """`noise:std=0.02` -> Perturbation, every value checked against its kind's range."""
    name, _, overrides = label.strip().partition(":")
    name = name.strip()
    if name not in KINDS:
        raise ValueError(f"unknown perturbation {name!r} in {label!r}; accepted: {_accepted()}")
    kind = KINDS[name]
    given: dict[str, float | int] = {}
    for key, raw in split_overrides(overrides, label):
        if key not in kind.params:
            raise ValueError(f"perturbation {label!r}: unknown key {key!r}; {name} takes {', '.join(kind.params)} ({kind.meaning})")
        param = kind.params[key]
        try:
            value = param.type(raw) if param.type is float else int(raw)
        except ValueError:
            raise ValueError(f"perturbation {label!r}: {key}={raw!r} is not {'a number' if param.type is float else 'an integer'}") from None
        if not math.isfinite(value) or not (value >= param.low if param.low_inclusive else value > param.low) or value > param.high:
            bracket = "[" if param.low_inclusive else "("
            raise ValueError(f"perturbation {label!r}: {key}={raw} is outside {bracket}{_format(param.low)}, {_format(param.high)}] ({kind.meaning})")
        given[key] = value
    missing = [key for key, param in kind.params.items() if param.default is None and key not in given]
    if missing:
        raise ValueError(f"perturbation {label!r} needs {', '.join(f'{k}=..' for k in missing)} ({kind.meaning})")
    params = tuple((key, given.get(key, param.default)) for key, param in kind.params.items())
    if name == "camera" and not any(value for _, value in params):
        raise ValueError(f"perturbation {label!r} moves the camera by nothing; give dx, dy or dz")
    if name == "texture" and not any(value for _, value in params):
        raise ValueError(f"perturbation {label!r} changes no texture; give srgb=P (a probability), gain=G or marked=1")
    return Perturbation(name, params)


def parse_perturbation_list(spec: str) -> list[Perturbation]:
    """`noise:std=0.02,occlude:size=0.2,p=0.1` -> one Perturbation per label, each label once."""
    perturbations = [parse_perturbation(label) for label in split_label_list(spec)]
    if not perturbations:
        raise ValueError(f"--perturb {spec!r} names no perturbation; accepted: {_accepted()}")
    labels = [p.label for p in perturbations]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise ValueError(f"--perturb lists {', '.join(repeated)} twice")
    return perturbations


def episode_seed(seed: int, suite: str, task: int, init_state: int, label: str) -> tuple[int, ...]:
    """The perturbation's random stream of one episode; the setting is not part of it (pairs share it)."""
    return (int(seed), zlib.crc32(suite.encode()), int(task), int(init_state), zlib.crc32(label.encode()))


class FramePerturber:
    """One episode's frame perturbation: call it on each frame in turn with the step index 0, 1, 2, ..."""

    def __init__(self, perturbation: Perturbation, seed: tuple[int, ...]):
        if perturbation.scene:
            raise ValueError(f"{perturbation.label} changes the scene at reset, not the frames (apply_scene)")
        self.perturbation = perturbation
        self.seed = tuple(seed)
        self._next_step = 0
        self._previous: np.ndarray | None = None  # stall: the frame delivered last
        self._occluder: tuple[int, int, int, np.ndarray, int] | None = None  # y, x, side, colour, frames left

    def __call__(self, frame: np.ndarray, step: int) -> np.ndarray:
        if step != self._next_step:
            raise ValueError(f"frame perturbation called for step {step}, expected step {self._next_step} (one call per step, in order)")
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 uint8 frame, got {frame.dtype} {frame.shape}")
        self._next_step += 1
        rng = np.random.default_rng([*self.seed, step])  # a function of (episode, step) alone
        out = getattr(self, f"_{self.perturbation.kind}")(frame, rng, step)
        self._previous = out
        return out

    def _noise(self, frame, rng, step):
        noise = rng.normal(0.0, self.perturbation["std"] * 255.0, frame.shape)
        return np.clip(np.rint(frame + noise), 0, 255).astype(np.uint8)

    def _flicker(self, frame, rng, step):
        offset = rng.uniform(-1.0, 1.0) * self.perturbation["amp"] * 255.0
        return np.clip(np.rint(frame + offset), 0, 255).astype(np.uint8)

    def _occlude(self, frame, rng, step):
        height, width = frame.shape[:2]
        if self._occluder is None and rng.random() < self.perturbation["p"]:
            side = max(1, round(self.perturbation["size"] * min(height, width)))
            y, x = int(rng.integers(0, height - side + 1)), int(rng.integers(0, width - side + 1))
            self._occluder = (y, x, side, rng.integers(0, 256, 3, dtype=np.uint8), int(self.perturbation["frames"]))
        if self._occluder is None:
            return frame.copy()
        y, x, side, colour, left = self._occluder
        out = frame.copy()
        out[y : y + side, x : x + side] = colour
        self._occluder = (y, x, side, colour, left - 1) if left > 1 else None
        return out

    def _stall(self, frame, rng, step):
        stalled = step > 0 and rng.random() < self.perturbation["p"]
        return self._previous.copy() if stalled else frame.copy()

    def _jitter(self, frame, rng, step):
        pad = int(self.perturbation["px"])
        dy, dx = (int(v) for v in rng.integers(-pad, pad + 1, size=2))
        padded = np.pad(frame, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        height, width = frame.shape[:2]
        return np.ascontiguousarray(padded[pad + dy : pad + dy + height, pad + dx : pad + dx + width])

    def _jpeg(self, frame, rng, step):
        from PIL import Image

        buffer = io.BytesIO()
        Image.fromarray(frame).save(buffer, format="JPEG", quality=int(self.perturbation["q"]))
        return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve undone (values in [0, 1]): what OpenGL samples from an sRGB texture."""
    values = np.asarray(values, dtype=np.float64)
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)


def png_marks_srgb(path: str | Path) -> bool:
    """Whether a PNG file carries an sRGB chunk (what MuJoCo >= 3.3.3's `colorspace="auto"` reads as sRGB)."""
    with open(path, "rb") as file:
        if file.read(8) != b"\x89PNG\r\n\x1a\n":
            return False
        while header := file.read(8):
            length, name = struct.unpack(">I4s", header)
            if name == b"sRGB":
                return True
            if name in (b"IDAT", b"IEND"):  # sRGB must come before the image data
                return False
            file.seek(length + 4, io.SEEK_CUR)
    return False


def marked_srgb_textures(xml: str) -> set[str]:
    """Names of the model's file textures whose PNG is marked sRGB (paths as the XML gives them)."""
    root = ElementTree.fromstring(xml)
    return {t.get("name", "") for t in root.iter("texture") if (t.get("file") or "").lower().endswith(".png")
            and Path(t.get("file")).is_file() and png_marks_srgb(t.get("file"))}


def _change_textures(model: Any, perturbation: Perturbation, rng: np.random.Generator | None, marked: set[str]) -> None:
    """Each texture in turn draws (sRGB or not, three gains) whether or not it changes, so a texture's draw
    does not depend on the others'; the change is one lookup table per channel over its bytes."""
    srgb, gain = float(perturbation["srgb"]), float(perturbation["gain"])
    if rng is None and (srgb or gain):
        raise ValueError(f"{perturbation.label} draws its changes at random: pass the episode's rng")
    levels = np.arange(256) / 255.0
    for texture in range(model.ntex):
        decode = bool(srgb) and rng.random() < srgb
        gains = rng.uniform(1.0 - gain, 1.0 + gain, 3) if gain else np.ones(3)
        decode = decode or (bool(perturbation["marked"]) and model.texture(texture).name in marked)
        if not decode and not gain:
            continue
        curve = srgb_to_linear(levels) if decode else levels
        tables = np.clip(np.rint(gains[:, None] * curve[None, :] * 255.0), 0, 255).astype(np.uint8)
        channels, where = int(model.tex_nchannel[texture]), texels(model, texture)
        pixels = model.tex_data[where].reshape(-1, channels)
        for channel in range(min(channels, 3)):  # an alpha channel stays
            pixels[:, channel] = tables[channel][pixels[:, channel]]
        model.tex_data[where] = pixels.reshape(-1)


def texels(model: Any, texture: int) -> slice:
    """Where texture `texture`'s bytes lie in `model.tex_data`."""
    start = int(model.tex_adr[texture])
    return slice(start, start + int(model.tex_width[texture]) * int(model.tex_height[texture]) * int(model.tex_nchannel[texture]))


def reads_texture_files(perturbation: Perturbation) -> bool:
    """Whether `apply_scene` needs the model's XML (`texture:marked=1` looks up the PNG files it names)."""
    return perturbation.kind == "texture" and bool(perturbation["marked"])


def apply_scene(model: Any, perturbation: Perturbation, camera: str, rng: np.random.Generator | None = None,
                xml: str = "") -> None:
    """Change a freshly loaded MuJoCo model (`mujoco.MjModel`) in place, before its render context exists
    (textures are copied to the GPU when it is made; `LiberoEnv.reset` calls this at the right moment).

    robosuite's hard reset reloads the model from XML on every reset, so nothing carries over to the next one.
    `rng` (the episode's: `episode_seed`) draws what a random kind (texture) changes; `xml`, the model's
    source, names the texture files that `texture:marked=1` reads.
    """
    if not perturbation.scene:
        raise ValueError(f"{perturbation.label} perturbs frames, not the scene (FramePerturber)")
    if perturbation.kind == "light":
        scale = float(perturbation["scale"])
        for array in (model.light_ambient, model.light_diffuse, model.light_specular):
            array *= scale
        headlight = model.vis.headlight
        headlight.ambient = np.asarray(headlight.ambient) * scale
        headlight.diffuse = np.asarray(headlight.diffuse) * scale
        headlight.specular = np.asarray(headlight.specular) * scale
    elif perturbation.kind == "camera":
        try:
            camera_id = model.camera(camera).id
        except KeyError:
            raise ValueError(f"the scene has no camera {camera!r} to move") from None
        model.cam_pos[camera_id] += np.array([perturbation["dx"], perturbation["dy"], perturbation["dz"]])
    elif perturbation.kind == "texture":
        if reads_texture_files(perturbation) and not xml:
            raise ValueError(f"{perturbation.label} reads the texture files: pass the model's XML")
        _change_textures(model, perturbation, rng, marked_srgb_textures(xml) if perturbation["marked"] else set())
    else:  # pragma: no cover - KINDS and this function list the same scene kinds
        raise AssertionError(perturbation.kind)
