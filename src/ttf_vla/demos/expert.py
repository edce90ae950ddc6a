"""A privileged-state pick-and-place expert for LIBERO's ``libero_object`` suite.

It reads object poses and the finger joints from the observation and object extents from the
MuJoCo model, and drives the OSC_POSE controller with clipped proportional position commands
(orientation held: the default gripper points down).

The expert is *memoryless*: every action is a function of the current state alone (no phase
counter, no rate limiter). A policy that sees only the camera image can imitate such an expert,
and the expert can label any state the policy reaches (recovery data, DAgger): with the gripper
closed on nothing it opens and re-approaches; with the object dropped it picks it up again.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ttf_vla.envs.libero import LiberoEnv

__all__ = ["ScriptedExpert", "Perturbation", "perturb"]

OPEN, CLOSE = -1.0, 1.0
ACTION_SCALE = 0.05  # metres per unit of position action (OSC_POSE output_max)
RELEASE_CLEARANCE = 0.04  # object bottom above the basket floor when it is let go
OPENING_FULL = 0.072  # finger opening (m) above which the hand counts as open (max ~0.0775)
OPENING_EMPTY = 0.006  # opening below which the fingers closed on nothing
FINGERS_STILL = 0.015  # opening speed (m/s) below which the fingers have stopped
FINGERS_OPENING = 0.03  # opening speed above which the hand is opening (a contact bounce is ~0.02)
CENTRED = 0.008  # horizontal distance (m) to the grip point under which the hand may pass the object's top
TOP_CLEARANCE = 0.01  # grip site above the object's top while the hand is off centre
SLOT_WIDTH = 0.015  # side approach: y offset (m) within which the fingers straddle the object as it slides in
SIDE_GRIP_BELOW_TOP = 0.02  # side approach: grip site at most this far below the top (palm ~33 mm above it)


def perturb(action: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """``action`` with Gaussian noise of std ``scale`` on the position dims (0-2), for DART-style
    collection: execute the perturbed action, record the clean one."""
    out = np.array(action, dtype=np.float64, copy=True)
    if scale > 0:
        out[:3] = np.clip(out[:3] + rng.normal(0.0, scale, size=3), -1.0, 1.0)
    return out


class Perturbation:
    """What is executed instead of the expert's action during collection.

    Gaussian noise of std ``noise`` on the translation every step, and with probability
    ``gripper_noise`` per step a burst of 5-15 steps with the gripper command inverted: the hand
    closes in the air or lets go, and the demonstration shows the recovery.
    """

    def __init__(self, rng: np.random.Generator, noise: float, gripper_noise: float = 0.0):
        self.rng, self.noise, self.gripper_noise = rng, noise, gripper_noise
        self._burst = 0

    def __call__(self, action: np.ndarray) -> np.ndarray:
        out = perturb(action, self.rng, self.noise)
        if self._burst == 0 and self.gripper_noise > 0 and self.rng.random() < self.gripper_noise:
            self._burst = int(self.rng.integers(5, 16))
        if self._burst:
            out[6] = -out[6]
            self._burst -= 1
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


def _ramp(x: float, lo: float, hi: float) -> float:
    """0 below ``lo``, 1 above ``hi``, linear between."""
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0))


class ScriptedExpert:
    """Memoryless pick-and-place expert for libero_object from privileged state.

    ``phase`` names the branch the last action came from (for logs and tests): approach, grasp,
    lift, transport, lower, release, retreat, or recover (approach while opening a hand that holds nothing).
    """

    def __init__(self, env: "LiberoEnv", max_speed: float = 1.0, gain: float = 1.0, side_approach: float = 0.0,
                 grip_below_top: float = SIDE_GRIP_BELOW_TOP):
        """Descending onto an object and rising with it follow one vertical line, and the two look alike in
        the camera. ``side_approach`` (m) tells them apart: the hand comes down this far behind the object
        (-x, the robot's side) and slides in at the grip height, the fingers straddling it along y, so that
        it is never above the object before it holds it. 0 keeps the vertical path. ``grip_below_top`` (m):
        with the side approach, how far below the object's top the grip site may go (the palm is ~33 mm above
        it, so it clears the top by 33 mm minus this)."""
        self._env = env
        self.side_approach = float(side_approach)
        self.grip_below_top = float(grip_below_top)
        raw = env.raw_env.env
        target, container = raw.obj_of_interest[:2]  # libero_object: [object, basket]
        self.target_key, self.basket_key = f"{target}_pos", f"{container}_pos"
        self._target, self._basket = target, container
        self.max_speed, self.gain = max_speed, gain
        self.phase = "approach"

    def reset(self, obs: dict) -> None:
        """Measure the object and the basket in the settled scene (geometry only, no episode state)."""
        raw = self._env.raw_env.env
        lo, hi = _z_extent(raw, self._target)
        z = float(obs[self.target_key][2])
        self._bottom, self._top = lo - z, hi - z  # extents relative to the body origin
        self._rest_z = z
        height = hi - lo
        # Fingers close around the middle of short objects (at least 12 mm up, off the table);
        # on tall bottles the hand (~33 mm above the grip site) must stay above the cap.
        self._grasp_rel = lo - z + max(0.5 * height, height - 0.03, 0.012)
        if self.side_approach:  # the hand slides in over the top: its palm must clear the cap by 1 cm
            self._grasp_rel = max(self._grasp_rel, self._top - self.grip_below_top)
        self._basket_floor, self._basket_top = _z_extent(raw, self._basket)
        # Closing starts up to this far above the grip point and the hand keeps descending while the
        # fingers close: a policy that closes a few frames early (the hand hides the object from the
        # camera, so the last centimetres look alike) still grips, with the fingertips below the top.
        self._close_above = float(np.clip(self._top - self._grasp_rel - 0.015, 0.008, 0.025))
        self.phase = "approach"

    def act(self, obs: dict) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(obs[self.target_key], dtype=np.float64)
        bsk = np.asarray(obs[self.basket_key], dtype=np.float64)
        fingers = np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64)
        opening = float(fingers[0] - fingers[1])
        speeds = np.asarray(obs["robot0_gripper_qvel"], dtype=np.float64)
        finger_speed = float(speeds[0] - speeds[1])  # > 0 while opening
        grip = obj + np.array([0.0, 0.0, self._grasp_rel])  # where the grip site should be
        to_grip = grip - eef
        hold = self._grasp_rel - self._bottom  # grip site height above the object's bottom
        lifted = obj[2] > self._rest_z + 0.01 and np.linalg.norm(obj[:2] - eef[:2]) < 0.05
        if lifted:  # an object that slipped in the fingers hangs lower: carry and release it by where it is
            hold = max(hold, float(eef[2] - obj[2] - self._bottom))
        top_z = obj[2] + self._top
        hover_z = top_z + 0.06
        carry_z = self._basket_top + hold + 0.02  # object bottom clear of the basket rim
        # Released low enough to drop in upright, with the (wide) hand still above the rim.
        release_z = max(self._basket_floor + hold + RELEASE_CLEARANCE, self._basket_top - 0.015)

        between = OPENING_EMPTY < opening < OPENING_FULL  # something stops the fingers
        near = np.linalg.norm(to_grip[:2]) < 0.03 and abs(to_grip[2]) < 0.04
        held = between and abs(finger_speed) < FINGERS_STILL and (near or lifted)
        over_basket = np.linalg.norm(obj[:2] - bsk[:2]) < 0.06 and obj[2] + self._bottom < self._basket_top + 0.03

        gripper, speed = CLOSE, self.max_speed
        if held:
            off = np.linalg.norm((bsk - eef)[:2])
            if eef[2] < carry_z - 0.03 and off > 0.04:
                self.phase, goal = "lift", np.array([eef[0], eef[1], carry_z])
                # Slow while the object leaves the table: the first lift frames look like the last
                # closing ones, so their labels should not differ much.
                speed = 0.3 + 0.7 * _ramp(obj[2] - self._rest_z, 0.005, 0.03)
            elif off > 0.02:
                # Funnel: full carry height far from the basket, down towards release over it.
                z = release_z + _ramp(off, 0.02, 0.04) * (carry_z - release_z)
                self.phase, goal = "transport", np.array([bsk[0], bsk[1], max(z, min(eef[2], carry_z))])
            elif eef[2] > release_z + 0.01:
                self.phase, goal = "lower", np.array([bsk[0], bsk[1], release_z])
            else:
                self.phase, goal, gripper = "release", np.array([bsk[0], bsk[1], release_z]), OPEN
        elif over_basket:
            self.phase, goal, gripper = "retreat", np.array([bsk[0], bsk[1], carry_z + 0.05]), OPEN
        elif near and between and finger_speed <= FINGERS_OPENING:
            self.phase, goal = "grasp", grip  # fingers closing on the object: keep closing
        else:
            # Approach with the hand open. A hand that is closed, or closing on nothing, opens on the
            # way: its motion is the approach's, so closed and open hands in the air never disagree.
            xy = float(np.linalg.norm(to_grip[:2]))
            if self.side_approach:
                goal, slow = self._side_goal(eef, grip, top_z, hover_z)
            else:
                goal, slow = self._top_goal(eef, grip, top_z, hover_z, xy)
            if opening >= OPENING_FULL and xy < 0.012 and -self._close_above < to_grip[2] < 0.008:
                self.phase = "grasp"
            else:
                self.phase, gripper = ("approach" if opening >= OPENING_FULL else "recover"), OPEN
                speed *= slow
        err = goal - eef
        cmd = np.clip(self.gain * err / ACTION_SCALE, -speed, speed)
        cmd[np.abs(err) < 0.002] *= 0.5  # dead-band: settle instead of dithering
        return np.concatenate([cmd, np.zeros(3), [gripper]]).astype(np.float64)

    def _top_goal(self, eef: np.ndarray, grip: np.ndarray, top_z: float, hover_z: float,
                  xy: float) -> tuple[np.ndarray, float]:
        """Down onto the object from above, then to the grip point. Returns the goal and the speed factor
        for an open hand."""
        path = grip[:2]
        # Off centre, the fingers stay above the top: a hand that lands on a cap (grip point below
        # it, as on mid-height bottles) is pressed there and its sideways correction stalls.
        floor = top_z + TOP_CLEARANCE if xy > CENTRED else -np.inf
        return _funnel(eef, path, grip[2], hover_z, floor)

    def _side_goal(self, eef: np.ndarray, grip: np.ndarray, top_z: float,
                   hover_z: float) -> tuple[np.ndarray, float]:
        """Down beside the object (``side_approach`` behind it), then in along x at the grip height."""
        back = eef[:2] - grip[:2]
        behind = -back[0]  # how far behind the object's axis the hand is (the robot's side)
        low = eef[2] < grip[2] + 0.015
        if low and abs(back[1]) < SLOT_WIDTH and -0.005 < behind < self.side_approach + 0.015:
            return grip.copy(), 0.5  # in the slot: slide in, the object passing between the fingers
        start = grip[:2] - [self.side_approach, 0.0]
        # Near the object but not in the slot: stay above it.
        floor = top_z + TOP_CLEARANCE if float(np.linalg.norm(back)) < self.side_approach - 0.02 else -np.inf
        return _funnel(eef, start, grip[2], hover_z, floor)


def _funnel(eef: np.ndarray, path: np.ndarray, grip_z: float, hover_z: float,
            floor_z: float) -> tuple[np.ndarray, float]:
    """The open hand's goal on its way down at ``path`` (x, y): the hover height away from it, descending
    to ``grip_z`` as the hand reaches it, never below ``floor_z``; and the speed factor (slower near it)."""
    to_path = float(np.linalg.norm(path - eef[:2]))
    z = max(grip_z + _ramp(to_path, 0.01, 0.04) * (hover_z - grip_z), floor_z)
    goal = np.array([path[0], path[1], max(z, eef[2] - 0.02) if to_path > 0.03 else z])
    return goal, (0.6 if to_path < 0.03 else 1.0)
