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

A label's canonical form lists every key of its kind in the order above, defaults filled in
(`occlude:size=0.25` -> `occlude:size=0.25,p=0.05,frames=10`): episode lines, resume and the report key on it.
"""

from __future__ import annotations

import io
import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..labels import split_label_list, split_overrides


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
        """The kind's strength axis: its main key's value (camera: the offset's length in metres)."""
        if self.kind == "camera":
            return math.sqrt(sum(float(v) ** 2 for _, v in self.params))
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


def apply_scene(model: Any, perturbation: Perturbation, camera: str) -> None:
    """Change a freshly loaded MuJoCo model (`mujoco.MjModel`) in place; call it before the reset's forward.

    robosuite's hard reset reloads the model from XML on every reset, so nothing carries over to the next one.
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
    else:  # pragma: no cover - KINDS and this function list the same scene kinds
        raise AssertionError(perturbation.kind)
