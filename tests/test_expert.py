"""The scripted expert (stage 01) lifts every training object where a top-down handle grasp is
possible, and over a sweep of yaws reaches a stated floor. Real physics, real geometry."""
import numpy as np
import pytest

import common as C

# Yaws (deg) where the handle lies across the closing axis (world y): the handle points along
# +-x, so the pads squeeze the loop's sides. The expert must lift the object at each of them.
ACROSS_YAWS = [0.0, 180.0]
SWEEP_YAWS = np.arange(12) * 30.0          # every 30 deg of the 360 deg sweep
# Floor of the 12-yaw sweep: a fixed-yaw gripper cannot take a closed handle loop that lies along
# the closing axis (README, "Stage 01"); measured ceilings over 50 yaws are in the README.
SWEEP_FLOOR = 0.4


@pytest.fixture(scope="module", params=C.TRAINING_OBJECTS)
def expert(request):
    env = C.make_env(request.param, render=False)
    yield C.ScriptedExpert(env, np.random.default_rng(0), noise=False, tries=6)
    env.close()


def test_expert_lifts_across_axis_and_meets_sweep_floor(expert):
    for yaw in ACROSS_YAWS:
        assert expert.plan(np.radians(yaw))[0] is not None, f"expert failed at yaw {yaw} deg"
    rate = np.mean([expert.plan(np.radians(y))[0] is not None for y in SWEEP_YAWS])
    assert rate >= SWEEP_FLOOR, f"expert lifted it at {rate:.0%} of 12 yaws, floor {SWEEP_FLOOR:.0%}"


@pytest.mark.parametrize("name", ["Mug D", "Pan"])
def test_live_and_replayed_episodes_lift_with_camera(name):
    """A live first try records one upright frame per step; a plan replayed from a reset lifts
    the object again (MuJoCo is deterministic, so a rehearsal can be replayed on camera)."""
    env = C.make_env(name, image_size=64, render=True)
    expert = C.ScriptedExpert(env, np.random.default_rng(0), noise=True, tries=6)
    frames = []
    plan, live = expert.plan(0.0, live=lambda obs, action: frames.append(C.image_from_obs(obs)))
    assert plan is not None
    if live:
        assert len(frames) > 20 and frames[0].shape == (64, 64, 3) and frames[0].std() > 10
    obs = env.reset()
    z0 = env.object_pose()[0][2]
    assert expert.run(obs, plan)
    assert env.object_pose()[0][2] - z0 >= C.LIFT_SUCCESS_M - 0.003
    env.close()


def test_voxels_and_grasp_candidates_follow_the_geometry():
    geom = C.load_geometry("Mug A")
    solid = C.voxelize(geom)
    voxel_volume = len(solid) * C.VOXEL_M ** 3
    assert abs(voxel_volume / geom.volumes.sum() - 1) < 0.15      # voxels fill the hulls
    handle_side, handle_start = C.GRASP_HANDLES[geom.folder]
    grasps = C.grasp_candidates(solid, (handle_side, handle_start), 0.0)
    assert grasps, "a handle pointing along +x must be graspable"
    best = grasps[0]
    assert handle_side * best.point[0] > handle_start - 0.005       # on the handle, not the body
    assert 0.005 <= best.thickness < C.grip_gap(best.level)
    # rotating the object by 180 deg mirrors the grasp through the object's centre
    mirrored = C.grasp_candidates(solid, (handle_side, handle_start), np.pi)[0]
    assert np.allclose(mirrored.point[:2], -best.point[:2], atol=0.006)
