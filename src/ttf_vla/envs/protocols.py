"""The LIBERO protocols a model family declares (policies.registry): what its reference evaluation does around the
policy. Pure numpy and PIL: simulator processes read a protocol by its name and import no torch.

Both run LIBERO's 10 wait steps (`envs.libero`), the suite's step budget (`envs.suites`), 256 x 256 renders and the
task's language as the instruction. They differ in:

    openvla  OpenVLA's and OpenVLA-OFT's `run_libero_eval.py`: `env.seed(0)`; each frame rotated 180 degrees, JPEG
             round trip, Lanczos-3 to 224, the 0.9-area centre crop (`preprocess_libero_frame`); the proprio as
             float32; the gripper binarised and inverted (`postprocess_action`).
    openpi   openpi's `examples/libero/main.py`: `env.seed(seed)` with the run's seed (7); each frame rotated 180
             degrees and `resize_with_pad` to 224 (PIL bilinear, aspect kept, centred on black; no JPEG, no crop);
             the state as float64, as its client sends it; the actions stepped as the policy answers them.

Which cameras and whether the proprio is read is the policy's declaration (`cameras`, `proprio_dim`); a protocol
says which LIBERO camera serves each of the policy's camera names and how the proprio is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from .preprocess import IMAGE_SIZE, _check_uint8, postprocess_action, preprocess_libero_frame, rotate_180

REFERENCE_SEED = 7  # every reference evaluation's default seed (OpenVLA's, OFT's, openpi's --seed)
# A policy's camera -> the LIBERO env's method that returns its frame (as rendered, upside down).
LIBERO_CAMERAS = {"primary": "frame", "wrist": "wrist_frame"}


@dataclass(frozen=True)
class LiberoProtocol:
    name: str  # recorded in run.json and (where it is not OpenVLA's) in each episode line
    env_seed: int | None  # the env's `env.seed(...)`; None: the run's --seed, as openpi's main.py passes its own
    image: str  # how a rendered frame becomes the policy's image: "openvla" or "openpi" (see the module's doc)
    center_crop: bool  # whether the protocol has OpenVLA's centre crop (then --no-center-crop may turn it off)
    proprio_dtype: str  # the dtype the proprio is read in
    action: str  # "openvla": gripper binarised and inverted; "raw": stepped as answered
    cameras: tuple[str, ...] = tuple(LIBERO_CAMERAS)  # the policy cameras it can render

    def __post_init__(self):
        for field, value, accepted in (("image", self.image, ("openvla", "openpi")), ("action", self.action, ("openvla", "raw")),
                                       ("proprio_dtype", self.proprio_dtype, ("float32", "float64"))):
            if value not in accepted:
                raise ValueError(f"LIBERO protocol {self.name!r}: {field} {value!r} is none of {', '.join(accepted)}")

    def seed_for(self, run_seed: int) -> int:
        """The env seed of a run whose --seed is `run_seed`."""
        return run_seed if self.env_seed is None else self.env_seed

    def check_center_crop(self, center_crop: bool | None) -> bool:
        """The run's centre crop: None takes the protocol's; a crop the protocol has not is refused."""
        if center_crop is None:
            return self.center_crop
        if center_crop and not self.center_crop:
            raise ValueError(f"the {self.name} LIBERO protocol has no centre crop; leave center_crop unset (or False)")
        return bool(center_crop)

    def frame_method(self, camera: str) -> str:
        if camera not in self.cameras:
            raise ValueError(f"LIBERO renders the cameras {', '.join(self.cameras)}; the policy reads {camera}")
        return LIBERO_CAMERAS[camera]

    def prepare(self, frame: np.ndarray, center_crop: bool) -> np.ndarray:
        """A rendered frame (upside down) -> the [224, 224, 3] uint8 image the policy receives."""
        if self.image == "openvla":
            return preprocess_libero_frame(frame, center_crop=center_crop)
        if center_crop:
            raise ValueError(f"the {self.name} LIBERO protocol has no centre crop")
        return resize_with_pad(rotate_180(_check_uint8(frame, "frame")), IMAGE_SIZE, IMAGE_SIZE)

    def read_proprio(self, env, obs) -> np.ndarray:
        if self.proprio_dtype == "float32":
            return env.proprio(obs)  # as OpenVLA-OFT's episodes always read it
        return env.proprio(obs, dtype=np.dtype(self.proprio_dtype))

    def env_action(self, action) -> np.ndarray:
        """A policy's action -> what `env.step` receives."""
        if self.action == "openvla":
            return postprocess_action(action)
        action = np.array(action, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"a LIBERO action has 7 values, got shape {action.shape}")
        return action

    def to_dict(self) -> dict:
        return {"name": self.name, "env_seed": "--seed" if self.env_seed is None else self.env_seed,
                "image": self.image, "proprio": self.proprio_dtype, "action": self.action}

    def describe(self, run_seed: int, center_crop: bool) -> str:
        images = {"openvla": "rotate 180, JPEG round trip, Lanczos-3 to 224" + (", centre crop 0.9" if center_crop else ""),
                  "openpi": "rotate 180, resize_with_pad to 224 (PIL bilinear, black bars)"}[self.image]
        action = {"openvla": "gripper binarised and inverted", "raw": "actions stepped as answered"}[self.action]
        return (f"LIBERO protocol {self.name}: env.seed({self.seed_for(run_seed)}), images {images}, "
                f"proprio {self.proprio_dtype}, {action}")


OPENVLA = LiberoProtocol("openvla", env_seed=0, image="openvla", center_crop=True, proprio_dtype="float32", action="openvla")
OPENPI = LiberoProtocol("openpi", env_seed=None, image="openpi", center_crop=False, proprio_dtype="float64", action="raw")
PROTOCOLS = {p.name: p for p in (OPENVLA, OPENPI)}


def protocol_named(name: str) -> LiberoProtocol:
    if name not in PROTOCOLS:
        raise ValueError(f"no LIBERO protocol named {name!r}; the protocols: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """[H, W, 3] uint8 -> [height, width, 3]: PIL bilinear to the largest size that fits with the aspect kept
    (each side truncated), pasted at the truncated half of the margin on black (openpi-client's image_tools,
    itself after tf.image.resize_with_pad). An image already that size comes back as it is."""
    image = _check_uint8(image, "image")
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    ratio = max(w / width, h / height)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = np.asarray(Image.fromarray(image).resize((rw, rh), resample=Image.BILINEAR))
    out = np.zeros((height, width, image.shape[2]), np.uint8)
    top, left = max(0, int((height - rh) / 2)), max(0, int((width - rw) / 2))
    out[top : top + rh, left : left + rw] = resized
    return out
