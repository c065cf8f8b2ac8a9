"""Every object folder in $DVK_ASSETS builds into the benchmark scene, rests on the table and
renders a non-blank image; the object table and splits match the paper (Sec. V)."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

import common as C

FOLDERS = sorted(p.name for p in Path(os.environ["DVK_ASSETS"]).iterdir() if (p / "model.obj").exists())


def test_paper_tables():
    assert len(C.PAPER_OBJECTS) == 24                        # 24 GSO objects (Sec. V)
    assert len(C.INTER_TEST) == 21 and set(C.INTER_TRAIN) == {"Mug D", "Pan", "Screwdriver"}
    assert len(C.INTRA_FOLDS) == 4
    for fold in C.INTRA_FOLDS:
        assert len(fold["train"]) == 3 and len(fold["test"]) == 1 and fold["test"][0] not in fold["train"]
    assert len({C.folder_name(n) for n in C.TRAINING_OBJECTS}) == 6      # Mug A-D, Pan, Screwdriver


def test_mirror_is_not_empty():
    assert len(FOLDERS) >= 18, f"expected the 18-object mirror under DVK_ASSETS, found {len(FOLDERS)}"


@pytest.mark.parametrize("folder", FOLDERS)
def test_object_builds_rests_and_renders(folder):
    env = C.make_env(folder, image_size=64, render=True)
    env.set_next_placement(yaw=0.7)
    obs = env.reset()
    start, _ = env.object_pose()
    for _ in range(30):                                      # 1.5 s of doing nothing
        obs, _, _, _ = env.step(np.zeros(4))
    end, quat = env.object_pose()
    image = C.image_from_obs(obs)
    lifted = env._check_success()
    env.close()
    h = env.geometry.extents[2]
    # rests: it settles by millimetres, neither falling through the table nor flying off
    assert abs(end[2] - start[2]) < 0.01, f"object moved {end[2] - start[2]:+.3f} m vertically"
    assert np.linalg.norm(end[:2] - start[:2]) < 0.01
    assert end[2] - h / 2 > C.TABLE_TOP_Z - 0.01
    assert not lifted
    # renders: a real image with structure, not a constant frame
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    assert image.std() > 10 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50


def test_recentred_mass_and_pieces():
    geom = C.load_geometry("Pan")
    assert np.allclose(geom.extents, [0.356, 0.204, 0.055], atol=0.005)    # SOURCES.md geometry table
    xml = C.object_mjcf(geom)
    masses = [float(tok.split('"')[1]) for tok in xml.split() if tok.startswith('mass="')]
    assert len(masses) == len(geom.hulls)
    # what the simulator compiled (robosuite may add or recompute masses): the object body weighs 0.3 kg
    env = C.make_env("Pan", render=False)
    assert abs(float(env.sim.model.body_mass[env.obj_body_id]) - C.OBJECT_MASS) < 1e-3
    env.close()


def test_any_gso_folder_name_works_and_unknown_names_fail_clearly():
    path = C.resolve_object("Threshold_Porcelain_Teapot_White")      # not one of the paper names
    assert path.name == "Threshold_Porcelain_Teapot_White"
    with pytest.raises(C.DVKError, match="did you mean 'Mug [ABCD]'"):
        C.resolve_object("Mug Z")
    with pytest.raises(C.DVKError, match="no assets"):
        C.resolve_object("Kidcup")
    assert C.resolve_object("mug d").name == C.PAPER_OBJECTS["Mug D"]           # any letter case
    assert C.resolve_object("room_essentials_mug_white_yellow").name == C.PAPER_OBJECTS["Mug D"]


@pytest.mark.parametrize("name", ["Mug Z", "mug z", "Müg D", "Mug/D", "../Mug D"])
def test_names_that_cannot_be_gso_folders_never_reach_the_network(monkeypatch, name):
    """Spaces, slashes or non-ASCII letters cannot be in a GSO folder name: even with downloads
    allowed, the resolver answers with close matches instead of building a URL from them."""
    monkeypatch.delenv("DVK_OFFLINE", raising=False)
    monkeypatch.setattr(C, "download_object", lambda *a: pytest.fail("tried to download"))
    with pytest.raises(C.DVKError, match="did you mean 'Mug D'|did you mean 'Mug [ABC]'"):
        C.resolve_object(name)


def test_look_at_quat_is_finite_looking_straight_down():
    import mujoco
    for pos, target in [((0, 0, 2), (0, 0, 0)), ((0, 0, 0), (0, 0, 2)), *((pos, target) for pos, target, _ in C.CAMERAS.values())]:
        q = C.look_at_quat(pos, target)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        view = -R.reshape(3, 3)[:, 2]                                  # the camera looks along its -z
        want = np.subtract(target, pos) / np.linalg.norm(np.subtract(target, pos))
        assert np.isfinite(q).all() and abs(np.linalg.norm(q) - 1) < 1e-9 and np.allclose(view, want)


def test_image_is_flipped_upright():
    env = C.make_env("Mug D", image_size=64, render=True)
    env.set_next_placement(0.0)
    obs = env.reset()
    image = C.image_from_obs(obs).astype(float)
    env.close()
    # the white table fills the bottom rows, the darker robot/background the top rows
    assert image[-8:].mean() > image[:8].mean() + 20


def test_relative_assets_path_works(monkeypatch, tmp_path):
    """The README's `export DVK_ASSETS=../shared/gso` is relative; the generated MJCF must still
    find the meshes from the cache folder."""
    assets = Path(os.environ["DVK_ASSETS"]).resolve()
    monkeypatch.chdir(assets.parent)
    monkeypatch.setenv("DVK_ASSETS", assets.name)
    monkeypatch.setenv("DVK_CACHE", str(tmp_path))
    env = C.make_env("Mug D", render=False)
    env.set_next_placement(0.0)
    env.reset()
    assert env.geometry.path.is_absolute() and abs(env.object_pose()[0][2] - C.TABLE_TOP_Z) < 0.1
    env.close()


def test_envs_of_two_objects_each_render_their_own_scene():
    """robosuite makes a GL context current only when it creates it: without make_render_current
    an env rendered through the context of the env made after it (04's rollout checks hold envs of
    every training object; Mug D's camera then showed the floor from another viewpoint)."""
    a = C.make_env("Mug D", 64, render=True)
    a.set_next_placement(0.0)
    first = C.image_from_obs(a.reset()).copy()
    b = C.make_env("Pan", 64, render=True)
    b.set_next_placement(1.0)
    pan = C.image_from_obs(b.reset())
    a.set_next_placement(0.0)
    again = C.image_from_obs(a.reset())
    assert np.array_equal(first, again)
    assert np.abs(first.astype(int) - pan).mean() > 3            # the two scenes differ: the test can fail
    a.close(), b.close()


def base_and_object_pixels(camera: str, size: int = 64) -> tuple[int, int]:
    """Pixels of the robot's base (mount, pedestal, link 0) and of the object at reset."""
    import mujoco
    env = C.make_env("Mug D", size, render=True, camera=camera)
    env.set_next_placement(0.0)
    env.reset()
    m = env.sim.model
    seg = env.sim.render(size, size, camera_name=C.CAMERA_NAME, segmentation=True)
    geoms = seg[..., 1][seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)]
    bodies = [m.body_id2name(int(m.geom_bodyid[g])) or "" for g in geoms]
    env.close()
    return (sum(b.startswith(("fixed_mount0_", "robot0_base", "robot0_link0")) for b in bodies),
            sum(b.startswith("obj_") for b in bodies))


def test_side_camera_frames_the_workspace_without_the_robot_base():
    """Issue 11: the front camera's keypoints sat mostly on the robot; the side camera keeps the
    base out of the frame and the object in it."""
    front, side = base_and_object_pixels("front"), base_and_object_pixels("side")
    assert front[0] > 0.05 * 64 * 64 and front[1] > 0             # the base fills part of the front view
    assert side[0] == 0 and side[1] > 0.03 * 64 * 64


def test_the_demos_camera_is_read_back_and_checked():
    spec = json.dumps(C.camera_spec("side"))
    assert C.camera_view({"camera": spec}) == "side"
    assert C.camera_view({}) == C.camera_view({"camera": json.dumps({"name": C.CAMERA_NAME})}) == "front"
    with pytest.raises(C.DVKError, match="camera 'top'"):
        C.camera_view({"camera": json.dumps({"view": "top"})})
    with pytest.raises(C.DVKError, match="unknown camera"):
        C.make_env("Mug D", camera="top")
