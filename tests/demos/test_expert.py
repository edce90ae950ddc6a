"""The memoryless expert's decisions on synthetic states (no simulator: geometry is stubbed)."""

from types import SimpleNamespace

import numpy as np
import pytest

from ttf_vla.demos import expert as E

OBJ = np.array([0.0, 0.1, 0.45])  # object body origin, resting
BASKET = np.array([0.1, -0.2, 0.42])
OPEN_HAND, ON_OBJECT, EMPTY_HAND = 0.078, 0.05, 0.002


@pytest.fixture
def expert(monkeypatch):
    # object from 0.43 to 0.53 m, basket floor 0.42 m and rim 0.50 m
    extents = {"milk_1": (0.43, 0.53), "basket_1": (0.42, 0.50)}
    monkeypatch.setattr(E, "_z_extent", lambda raw, name: extents[name])
    env = SimpleNamespace(raw_env=SimpleNamespace(env=SimpleNamespace(obj_of_interest=["milk_1", "basket_1"])))
    ex = E.ScriptedExpert(env)
    ex.reset(_obs(eef=[0.0, 0.0, 0.9]))
    return ex


def _obs(eef, obj=OBJ, opening=OPEN_HAND, finger_speed=0.0, basket=BASKET):
    half, v = opening / 2, finger_speed / 2
    return {"robot0_eef_pos": np.asarray(eef, float), "milk_1_pos": np.asarray(obj, float), "basket_1_pos": np.asarray(basket, float),
            "robot0_gripper_qpos": np.array([half, -half]), "robot0_gripper_qvel": np.array([v, -v])}


def _grip(ex, obj=OBJ):
    return np.asarray(obj) + [0.0, 0.0, ex._grasp_rel]


def test_far_open_hand_approaches_with_the_gripper_open(expert):
    action = expert.act(_obs(eef=[0.3, 0.3, 0.8]))
    assert expert.phase == "approach" and action[6] == E.OPEN
    assert action[0] < 0 and action[1] < 0 and action[2] < 0  # towards the object and down
    assert np.all(action[3:6] == 0) and np.all(np.abs(action[:3]) <= 1)


def test_open_hand_at_the_grip_point_closes(expert):
    action = expert.act(_obs(eef=_grip(expert)))
    assert expert.phase == "grasp" and action[6] == E.CLOSE


def test_closing_starts_just_above_the_grip_point_and_the_hand_keeps_descending(expert):
    # the last centimetres before the grip look alike from the camera: closing early must still grip
    action = expert.act(_obs(eef=_grip(expert) + [0.0, 0.0, 0.9 * expert._close_above]))
    assert expert.phase == "grasp" and action[6] == E.CLOSE and action[2] < 0
    action = expert.act(_obs(eef=_grip(expert) + [0.0, 0.0, expert._close_above + 0.005]))
    assert expert.phase == "approach" and action[6] == E.OPEN and action[2] < 0
    # on the test object (top 4 cm above the grip point) the window is 2.5 cm, at most
    assert 0.008 <= expert._close_above <= 0.025


def test_an_off_centre_hand_keeps_its_fingers_above_the_top_and_a_centred_one_goes_down(expert):
    # the grip point is 3 cm below the test object's top: landing on the top would stall the hand there
    top = OBJ[2] + expert._top
    off = [1.5 * E.CENTRED, 0.0, 0.0]
    beside = expert.act(_obs(eef=_grip(expert) + off))  # slid off the object at grip height: rise first
    assert expert.phase == "approach" and beside[2] > 0 and beside[0] < 0
    above = expert.act(_obs(eef=[OBJ[0] + off[0], OBJ[1], top + E.TOP_CLEARANCE]))
    assert abs(above[2]) < 0.05 and above[0] < 0  # centres at that height
    centred = expert.act(_obs(eef=[OBJ[0] + 0.5 * E.CENTRED, OBJ[1], top + E.TOP_CLEARANCE]))
    assert centred[2] < -0.5  # then passes the top towards the grip point


def test_the_lift_is_slow_until_the_object_leaves_the_table(expert):
    grip = _grip(expert)
    slow = expert.act(_obs(eef=grip, opening=ON_OBJECT))
    raised = OBJ + [0.0, 0.0, 0.04]
    fast = expert.act(_obs(eef=_grip(expert, raised), obj=raised, opening=ON_OBJECT))
    assert expert.phase == "lift" and slow[2] == pytest.approx(0.3) and fast[2] == pytest.approx(1.0)


def test_closing_on_the_object_keeps_closing_despite_a_contact_bounce(expert):
    expert.act(_obs(eef=_grip(expert), opening=0.055, finger_speed=0.02))
    assert expert.phase == "grasp"


def test_a_hand_closed_on_nothing_opens_while_it_approaches(expert):
    action = expert.act(_obs(eef=[0.2, 0.2, 0.6], opening=EMPTY_HAND))
    assert expert.phase == "recover" and action[6] == E.OPEN
    # the motion is the open hand's: from one image, closed and open hands in the air get the same move
    np.testing.assert_array_equal(action[:6], expert.act(_obs(eef=[0.2, 0.2, 0.6]))[:6])
    # closed at the grip point but on nothing (the object was missed): open again, not re-close
    expert.act(_obs(eef=_grip(expert), opening=EMPTY_HAND))
    assert expert.phase == "recover"
    # and while it opens there, it does not close again halfway
    expert.act(_obs(eef=_grip(expert), opening=0.03, finger_speed=0.15))
    assert expert.phase == "recover"


def test_held_object_is_lifted_then_carried_then_released(expert):
    grip = _grip(expert)
    action = expert.act(_obs(eef=grip, opening=ON_OBJECT))
    assert expert.phase == "lift" and action[6] == E.CLOSE and action[2] > 0 and np.allclose(action[:2], 0)
    high_obj = OBJ + [0.0, 0.0, 0.2]
    action = expert.act(_obs(eef=_grip(expert, high_obj), obj=high_obj, opening=ON_OBJECT))
    assert expert.phase == "transport" and action[6] == E.CLOSE and action[0] > 0 and action[1] < 0
    over = np.array([BASKET[0], BASKET[1], 0.5])
    expert.act(_obs(eef=_grip(expert, over) + [0, 0, 0.05], obj=over + [0, 0, 0.05], opening=ON_OBJECT))
    assert expert.phase == "lower"
    release_obj = np.array([BASKET[0], BASKET[1], 0.40]) + [0, 0, 0.0]
    action = expert.act(_obs(eef=_grip(expert, release_obj) - [0, 0, 0.2], obj=release_obj - [0, 0, 0.2], opening=ON_OBJECT))
    assert expert.phase == "release" and action[6] == E.OPEN


def test_an_object_that_slipped_in_the_fingers_is_carried_higher(expert):
    hand = np.array([OBJ[0], OBJ[1], 0.60])  # 1 cm above the carry height of an object held where planned
    where_planned = expert.act(_obs(eef=hand, obj=hand - [0, 0, expert._grasp_rel], opening=ON_OBJECT))
    assert expert.phase == "transport" and where_planned[2] < 0
    slipped = expert.act(_obs(eef=hand, obj=hand - [0, 0, expert._grasp_rel + 0.03], opening=ON_OBJECT))
    assert expert.phase == "transport" and slipped[2] > 0  # it hangs 3 cm lower: up, to clear the rim


def test_a_dropped_object_in_the_basket_means_retreat(expert):
    action = expert.act(_obs(eef=[BASKET[0], BASKET[1], 0.62], obj=BASKET + [0, 0, 0.03], opening=0.06, finger_speed=0.1))
    assert expert.phase == "retreat" and action[6] == E.OPEN and action[2] > 0


def test_actions_depend_on_the_state_only(expert):
    states = [_obs(eef=[0.3, 0.3, 0.8]), _obs(eef=_grip(expert), opening=ON_OBJECT), _obs(eef=[0.2, 0.2, 0.6], opening=EMPTY_HAND)]
    first = [expert.act(s) for s in states]
    again = [expert.act(s) for s in reversed(states)][::-1]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)


def test_perturbation_noises_translation_and_inverts_gripper_in_bursts():
    action = np.array([0.1, 0.2, -0.3, 0, 0, 0, -1.0])
    quiet = E.Perturbation(np.random.default_rng(0), noise=0.0)
    np.testing.assert_array_equal(quiet(action), action)
    noisy = E.Perturbation(np.random.default_rng(0), noise=0.1)
    out = noisy(action)
    assert not np.allclose(out[:3], action[:3]) and np.array_equal(out[3:], action[3:])
    bursts = E.Perturbation(np.random.default_rng(1), noise=0.0, gripper_noise=0.05)
    flipped = np.array([bursts(action)[6] == E.CLOSE for _ in range(2000)])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, flipped.astype(int), 0])))[::2]  # lengths of inverted stretches
    assert 0.05 < flipped.mean() < 0.6 and runs.min() >= 5


def test_side_approach_comes_down_behind_the_object_and_slides_in_at_the_grip_height(expert):
    side = E.ScriptedExpert(expert._env, side_approach=0.06)
    side.reset(_obs(eef=[0.0, 0.0, 0.9]))
    top = OBJ[2] + side._top
    assert side._grasp_rel == pytest.approx(side._top - E.SIDE_GRIP_BELOW_TOP)  # higher than the vertical grip
    grip = _grip(side)
    above = side.act(_obs(eef=[OBJ[0], OBJ[1], top + 0.06]))
    assert above[0] < -0.5 and abs(above[2]) < 0.05  # above the object: first back, not down
    beside = side.act(_obs(eef=[OBJ[0] - 0.06, OBJ[1], top + 0.06]))
    assert beside[2] < -0.5 and abs(beside[0]) < 0.05  # behind it: straight down
    low = side.act(_obs(eef=grip - [0.05, 0.0, 0.0]))
    assert side.phase == "approach" and low[0] > 0.2 and abs(low[2]) < 0.05 and low[6] == E.OPEN  # in the slot: in along x
    at_grip = side.act(_obs(eef=grip - [0.005, 0.0, 0.0]))
    assert side.phase == "grasp" and at_grip[6] == E.CLOSE
    off_slot = side.act(_obs(eef=grip - [0.02, 0.03, 0.0]))  # low, near, but a finger would hit it
    assert off_slot[2] > 0.1 and off_slot[6] == E.OPEN  # up above the top first
