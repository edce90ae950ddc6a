"""A privileged-state pick-and-place expert for LIBERO's ``libero_object`` suite.

It reads object poses from the observation and object extents from the MuJoCo model, and drives
the OSC_POSE controller with clipped proportional position commands (orientation held: the
default gripper points down). The motions are meant to be imitated from images, so they are
smooth (rate-limited), deterministic and follow the same phase sequence every episode.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ttf_vla.envs.libero import LiberoEnv

__all__ = ["ScriptedExpert", "perturb"]

OPEN, CLOSE = -1.0, 1.0
ACTION_SCALE = 0.05  # metres per unit of position action (OSC_POSE output_max)
RELEASE_CLEARANCE = 0.04  # object bottom above the basket floor when it is let go


def perturb(action: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """``action`` with Gaussian noise of std ``scale`` on the position dims (0-2), for DART-style
    collection: execute the perturbed action, record the clean one."""
    out = np.array(action, dtype=np.float64, copy=True)
    if scale > 0:
        out[:3] = np.clip(out[:3] + rng.normal(0.0, scale, size=3), -1.0, 1.0)
    return out


def _z_extent(env: Any, name: str) -> tuple[float, float]:
    """World z range of the collision geoms of object ``name`` (its body and descendants)."""
    m, d = env.sim.model._model, env.sim.data._data
    root = env.obj_body_id[name]
    zs = []
    for g in range(m.ngeom):
        b = m.geom_bodyid[g]
        while b not in (0, root):
            b = m.body_parentid[b]
        if b != root or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
            continue
        center, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        rot = d.geom_xmat[g].reshape(3, 3)
        for s in itertools.product((-1.0, 1.0), repeat=3):
            zs.append((d.geom_xpos[g] + rot @ (center + np.asarray(s) * half))[2])
    return float(min(zs)), float(max(zs))


class ScriptedExpert:
    """Pick-and-place expert for libero_object from privileged object poses."""

    # (phase, gripper) in order; each phase ends when its target is reached or it times out.
    PHASES = ("approach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat")
    TIMEOUT = {"approach": 60, "descend": 30, "grasp": 10, "lift": 60, "transport": 80, "lower": 25, "release": 8, "retreat": 10**9}

    def __init__(self, env: "LiberoEnv", max_speed: float = 1.0, gain: float = 1.0, max_accel: float = 0.2):
        self._env = env
        raw = env.raw_env.env
        target, container = raw.obj_of_interest[:2]  # libero_object: [object, basket]
        self.target_key, self.basket_key = f"{target}_pos", f"{container}_pos"
        self._target, self._basket = target, container
        self.max_speed, self.gain, self.max_accel = max_speed, gain, max_accel
        self.phase = "approach"

    # ----------------------------------------------------------------- episode
    def reset(self, obs: dict) -> None:
        """Start a new episode: measure the object and basket heights in the settled scene."""
        raw = self._env.raw_env.env
        lo, hi = _z_extent(raw, self._target)
        z = float(obs[self.target_key][2])
        self._bottom, self._top = lo - z, hi - z  # extents relative to the body origin
        height = hi - lo
        # Fingers close around the middle of short objects (at least 12 mm up, off the table);
        # on tall bottles the hand (~33 mm above the grip site) must stay above the cap.
        self._grasp_rel = lo - z + max(0.5 * height, height - 0.03, 0.012)
        self._basket_floor, self._basket_top = _z_extent(raw, self._basket)
        self.phase = "approach"
        self._t = 0
        self._prev = np.zeros(3)

    def _next(self) -> None:
        self.phase = self.PHASES[self.PHASES.index(self.phase) + 1]
        self._t = 0

    # ----------------------------------------------------------------- control
    def act(self, obs: dict) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(obs[self.target_key], dtype=np.float64)
        bsk = np.asarray(obs[self.basket_key], dtype=np.float64)
        grasp_z = obj[2] + self._grasp_rel
        hover_z = obj[2] + self._top + 0.06
        # Carry the object with its bottom clear of the basket rim; release it low enough to drop
        # in upright, but with the (wide) hand still above the rim.
        hold = self._grasp_rel - self._bottom  # eef height above the object's bottom
        carry_z = self._basket_top + hold + 0.02
        release_z = max(self._basket_floor + hold + RELEASE_CLEARANCE, self._basket_top - 0.015)

        for _ in range(3):  # a reached target moves straight on to the next phase
            p, gripper, speed = self.phase, OPEN, self.max_speed
            if p == "approach":
                goal, tol = np.array([obj[0], obj[1], max(hover_z, eef[2] - 0.02)]), (0.01, 0.03)
            elif p == "descend":
                goal, tol, speed = np.array([obj[0], obj[1], grasp_z]), (0.01, 0.008), 0.6 * speed
            elif p == "grasp":
                goal, tol, gripper = np.array([obj[0], obj[1], grasp_z]), None, CLOSE
            elif p == "lift":
                goal, tol, gripper = np.array([eef[0], eef[1], carry_z]), (1.0, 0.015), CLOSE
                goal[:2] = self._lift_xy
            elif p == "transport":
                goal, tol, gripper = np.array([bsk[0], bsk[1], carry_z]), (0.015, 0.03), CLOSE
            elif p == "lower":
                goal, tol, gripper = np.array([bsk[0], bsk[1], release_z]), (0.02, 0.01), CLOSE
            elif p == "release":
                goal, tol = np.array([bsk[0], bsk[1], release_z]), None
            else:  # retreat: back up and wait
                goal, tol = np.array([bsk[0], bsk[1], carry_z + 0.05]), None
            err = goal - eef
            reached = tol is not None and np.linalg.norm(err[:2]) < tol[0] and abs(err[2]) < tol[1]
            if (reached or self._t >= self.TIMEOUT[p]) and p != "retreat":
                if p == "grasp":
                    self._lift_xy = eef[:2].copy()
                self._next()
                continue
            break
        self._t += 1
        # Proportional command, speed-clipped, then rate-limited so consecutive actions are smooth.
        cmd = np.clip(self.gain * err / ACTION_SCALE, -speed, speed)
        cmd = self._prev + np.clip(cmd - self._prev, -self.max_accel, self.max_accel)
        cmd[np.abs(err) < 0.002] *= 0.5  # dead-band: settle instead of dithering
        self._prev = cmd
        return np.concatenate([cmd, np.zeros(3), [gripper]]).astype(np.float64)
