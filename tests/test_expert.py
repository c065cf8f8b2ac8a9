"""The scripted expert (stage 01) plans from the collision geometry alone: it lifts every training
mug where its handle lies along the closing axis (a rim pinch), a folder no table ever named, the
screwdriver lying along the closing axis (turned first), keeps one plan over the yaws where its
rehearsal jumps between plans (--steady-plans), and says in one line why it cannot grasp
an object that offers no pinch. Real physics, real geometry."""
import math

import numpy as np
import pytest

import common as C

# The GSO mugs' handles point along the object's x axis: at these yaws they lie along world y,
# the axis the fingers close along, where no top-down pinch of the handle exists.
ALONG_YAWS = [90.0, 270.0]


def make_expert(name, tries=6):
    env = C.make_env(name, render=False)
    return env, C.ScriptedExpert(env, np.random.default_rng(0), noise=False, tries=tries)


@pytest.mark.parametrize("name", C.MUGS)
def test_mug_lifts_where_its_handle_lies_along_the_closing_axis(name):
    env, expert = make_expert(name)
    ext = env.geometry.extents
    assert ext[0] > ext[1] + 0.02, "the handle should stick out along the object's x axis"
    for yaw in ALONG_YAWS:
        plan, _ = expert.plan(math.radians(yaw))
        assert plan is not None, f"{name} not lifted at yaw {yaw} deg"
        assert plan.grasp.kind == "rim" and plan.turn == 0.0
    env.close()


def test_unnamed_folder_gets_a_plan_and_lifts():
    """The school bell was never in any grasp table: the search over its whole body finds pinches."""
    env, expert = make_expert("Bell", tries=3)
    assert expert.candidates(0.0), "no pinch found on the bell"
    assert expert.plan(0.0)[0] is not None
    env.close()


def test_screwdriver_along_the_closing_axis_is_turned_then_lifted():
    """Lying along y the screwdriver offers no pinch (every cross-section along y is its length):
    the expert turns it with the closed gripper first, then pinches it, within the horizon."""
    env, expert = make_expert("Screwdriver")
    assert expert.candidates(math.radians(90.0)) == []
    steps = []
    plan, _ = expert.plan(math.radians(90.0), rehearsal=steps)
    assert plan is not None and plan.turn != 0.0
    assert len(steps) < C.HORIZON
    env.close()


def test_steady_plans_keep_one_plan_where_the_rehearsal_jumps():
    """01 --steady-plans on the screwdriver at 4 yaws (0, 90, 180, 270): the rehearsal's first plan
    that lifts jumps between pinch 0 (0, 180) and a turn (90, 270, no pinch there); one turn lifts
    at all four, so the steady choice is that turn everywhere, and plan() then tries it first (and
    it lifts) where the rehearsal alone pinches without turning."""
    env, expert = make_expert("Screwdriver", tries=3)
    plan, _ = expert.plan(0.0)
    assert plan is not None and plan.turn == 0.0
    lifts, changes_before, changes = expert.steady_plans(4)
    menu, choice = expert.steady
    assert lifts.shape == (4, len(menu)) and list(lifts[:, 0]) == [True, False, True, False]
    assert changes_before == 4 and changes == 0
    assert len(set(choice)) == 1 and menu[choice[0]][2] != 0.0 and lifts[:, choice[0]].all()
    plan, _ = expert.plan(0.0)
    assert plan is not None and plan.turn == menu[choice[0]][2]
    env.close()


@pytest.mark.parametrize("name", ["Mug D", "Pan"])
def test_replay_repeats_the_rehearsal_on_camera(name):
    """A rehearsal with the camera off and its replay with the camera on take the same actions
    (MuJoCo is deterministic) and both lift the object; frames are upright and real."""
    env = C.make_env(name, image_size=64, render=True)
    expert = C.ScriptedExpert(env, np.random.default_rng(0), noise=True, tries=6)
    rehearsal, frames, actions = [], [], []
    plan, live = expert.plan(0.3, rehearsal=rehearsal)
    assert plan is not None and not live and len(rehearsal) > 20

    def record(obs, action):
        frames.append(C.image_from_obs(obs))
        actions.append(action)

    obs = env.reset()
    z0 = env.object_pose()[0][2]
    assert expert.run(obs, plan, live=record)
    assert np.array_equal(np.stack(actions), np.stack(rehearsal))
    assert env.object_pose()[0][2] - z0 >= C.LIFT_SUCCESS_M - 0.003
    assert frames[0].shape == (64, 64, 3) and frames[0].std() > 10
    # the gripper command is held, never pulsed: one switch, from the opening level to +1
    grip = np.stack(actions)[:, 3]
    assert set(np.unique(grip)) <= {-1.0, 0.0, 1.0} and np.count_nonzero(np.diff(grip)) == 1
    env.close()


def test_voxels_and_the_rule_follow_the_geometry():
    geom = C.load_geometry("Mug A")
    solid = C.voxelize(geom)
    voxel_volume = len(solid) * C.VOXEL_M ** 3
    assert abs(voxel_volume / geom.volumes.sum() - 1) < 0.15      # voxels fill the hulls
    com = solid.mean(0)
    # handle along +y (yaw 90): the rim pinch on the other side, in line with the centre of mass
    best = C.grasp_candidates(solid, math.radians(90))[0]
    assert best.kind == "rim" and best.point[1] < -0.03
    assert abs(best.point[0] - (-com[1])) <= 0.0075                # world x of the centre of mass at yaw 90
    assert 0.005 <= best.thickness < C.grip_gap(best.level) - 0.006 + 1e-9
    assert best.point[2] > geom.extents[2] / 2 - 0.03                # near the rim, not down the cup
    # rotating the object by 180 deg mirrors the pinch through the object's centre
    mirrored = C.grasp_candidates(solid, math.radians(270))[0]
    assert np.allclose(mirrored.point[:2], -best.point[:2], atol=0.006)


def test_the_rule_changes_side_only_twice_per_turn():
    """One target per state: over a full turn the best pinch of Mug D stays on one side of the
    centre of mass and jumps to the other only where the handle points along x (twice), and it
    moves by at most a few mm between yaws 10 deg apart everywhere else. The old bounding-box
    side test flipped at 6 of these 36 yaws: demos a BC policy averages into the mug's middle."""
    solid = C.voxelize(C.load_geometry("Mug D"))
    points = np.stack([C.grasp_candidates(solid, math.radians(y))[0].point for y in range(0, 360, 10)])
    side = np.sign(points[:, 1])
    flips = np.flatnonzero(side != np.roll(side, 1))
    assert len(flips) == 2
    steps = np.linalg.norm(points - np.roll(points, 1, axis=0), axis=1)
    assert np.all(np.delete(steps, flips) < 0.008)


def test_the_fewest_switches_choice_of_plan():
    """01 --steady-plans (common.fewest_switches): on a planted lift map (yaw x plan) the choice
    changes plan as rarely as the map allows around the circle, only ever picks a plan that lifts
    there, prefers the earlier plan among as few changes, and skips yaws where nothing lifts."""
    fewest_switches, switches = C.fewest_switches, C.plan_switches
    lifts = np.array([[1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 1, 1], [1, 0, 1], [0, 0, 0], [1, 0, 0]], bool)
    choice, n = fewest_switches(lifts)
    assert n == 2 == switches(choice)                           # plan 0 -> 1 -> 0: two switches is the least
    assert choice[5] == -1 and all(lifts[i, c] for i, c in enumerate(choice) if c >= 0)
    rehearsal = C.first_that_lifts(lifts)
    assert switches(rehearsal) >= n
    # one plan lifts everywhere: no switch; where two do, the earlier one
    choice, n = fewest_switches(np.array([[1, 0, 1], [1, 1, 1], [0, 1, 1], [1, 0, 1]], bool))
    assert list(choice) == [2, 2, 2, 2] and n == 0
    assert list(fewest_switches(np.ones((5, 3), bool))[0]) == [0] * 5
