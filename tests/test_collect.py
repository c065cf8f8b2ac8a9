"""Stage 01 end to end at the tiny preset: well-formed demo files whose episodes lift the object,
and one clear line (exit 2, no traceback) for each error a user can cause."""
import json
from pathlib import Path

import numpy as np
import pytest

import common as C
from conftest import run_script, user_error


def test_tiny_collection_writes_well_formed_npz(tiny_demos):
    out, result = tiny_demos
    preset = C.PRESETS["tiny"]
    for name in preset["objects"]:
        folder = C.folder_name(name)
        demo = C.load_npz(out / f"{folder}.npz", "01_collect_demos.py")
        T, S = len(demo["images"]), preset["image_size"]
        starts = demo["episode_starts"]
        E = len(starts) - 1
        assert E == preset["demos"]
        assert demo["images"].shape == (T, S, S, 3) and demo["images"].dtype == np.uint8
        assert demo["proprio"].shape == (T, C.PROPRIO_DIM) and demo["actions"].shape == (T, 4)
        assert starts[0] == 0 and starts[-1] == T and np.all(np.diff(starts) > 20)
        assert demo["yaw"].shape == (E,) and demo["grasp_point"].shape == (E, 3)
        assert demo["grasp_kind"].shape == (E,) and set(demo["grasp_kind"]) <= set(C.GRASP_KINDS)
        pose = demo["object_pose"]                                 # T x 7: xyz + quat wxyz, per frame
        assert pose.shape == (T, 7) and pose.dtype == np.float32
        assert np.allclose(np.linalg.norm(pose[:, 3:], axis=1), 1, atol=1e-4)
        assert np.all(np.abs(demo["actions"]) <= 1.0) and np.isfinite(demo["proprio"]).all()
        assert str(demo["object"]) == folder and int(demo["image_size"]) == S
        assert json.loads(str(demo["camera"]))["name"] == C.CAMERA_NAME
        for e in range(E):
            ep = slice(starts[e], starts[e + 1])
            eef_z = demo["proprio"][ep, 2]
            # the episode ends holding the object up: the hand rose >= 8 cm from its lowest point
            assert eef_z[-1] - eef_z.min() > 0.08
            assert demo["actions"][ep][-1, 3] == 1.0            # gripper closed at the end
            assert demo["images"][ep].std() > 10                  # real frames, not blank
            # the object's recorded pose: resting at the start, lifted near the end
            assert pose[ep][-1, 2] - pose[ep][0, 2] > C.LIFT_SUCCESS_M - 0.02
            yaw0 = C.yaw_of(pose[ep][0, 3:].astype(float))
            assert abs(np.angle(np.exp(1j * (yaw0 - demo["yaw"][e])))) < 0.02
        assert (out / f"{folder}_contact.png").exists()
        line = next(l for l in result.stdout.splitlines() if l.strip().startswith(f"{C.display_name(folder)}:"))
        assert "attempts" in line and "ms/frame" in line and "render" in line and "step" in line
        assert all(f"{k} {int((demo['grasp_kind'] == k).sum())}" in line for k in set(demo["grasp_kind"]))
        assert f"turned first {np.count_nonzero(demo['turn_deg'])}" in line
    assert not list(out.glob("*.tmp*")), "temporary files left behind"


def test_steady_plans_record_the_swept_choice(tmp_path):
    """--steady-plans 4 on the screwdriver: the sweep's line reports the rehearsal's first plan that
    lifts changing 4 times over the 4 yaws and the steady choice 0 times (one turn lifts at all four,
    tests/test_expert.py); the first demo is that turn (a demo where it fails at the jittered
    placement falls back to the rehearsal's order, and says so), and every demo lifts."""
    result = run_script("01_collect_demos.py", "--preset", "tiny", "--objects", "Screwdriver", "--demos", "2",
                        "--image-size", "32", "--steady-plans", "4", "--out", tmp_path)
    assert "over 4 yaws the rehearsal's first plan that lifts changes 4 times, the steady choice 0 times" in result.stdout
    demo = C.load_npz(tmp_path / f"{C.folder_name('Screwdriver')}.npz", "01_collect_demos.py")
    assert int(demo["steady_plans"]) == 4
    used = demo["steady_plan"]
    assert used[0] and np.allclose(demo["turn_deg"][used], 60.0)
    assert f"steady plan {int(used.sum())}" in result.stdout
    starts, pose = demo["episode_starts"], demo["object_pose"]
    for e in range(len(starts) - 1):
        assert pose[starts[e + 1] - 1, 2] - pose[starts[e], 2] > C.LIFT_SUCCESS_M - 0.02


def test_dagger_takes_over_where_the_policy_failed_after_the_base_demos(tiny_demos, tmp_path):
    """01 --dagger: a barely trained state-mlp (tiny preset, no checks) is rolled out on Mug D; its
    file holds the base's demos first, byte for byte, then one episode per failed rollout that the
    expert took over: it starts in the state the policy's own steps reach (the policy rolled out
    again for takeover_step steps at the episode's placement puts the hand exactly there) and lifts
    the object. 04 --first-frame refuses such episodes (their first frame is not the scene at rest)."""
    base, runs, out = tiny_demos[0], tmp_path / "runs", tmp_path / "dagger"
    run_script("04_train_bc.py", "--preset", "tiny", "--encoder", "state", "--demos", base, "--runs", runs,
               "--eval-rollouts", 0, "--epochs", 2)
    policy_pt = runs / "inter_state-mlp_s0" / "policy.pt"
    r = run_script("01_collect_demos.py", "--preset", "tiny", "--objects", "Mug D", "--dagger", policy_pt,
                   "--dagger-base", base, "--dagger-rollouts", 2, "--out", out)
    folder = C.folder_name("Mug D")
    old, new = (C.load_npz(d / f"{folder}.npz", "01") for d in (base, out))
    E, T = len(old["episode_starts"]) - 1, len(old["actions"])
    for k in ("images", "proprio", "actions", "object_pose"):
        assert np.array_equal(new[k][:T], old[k]), k
    assert list(new["source"][:E]) == ["scripted"] * E and not new["takeover_step"][:E].any()
    starts, taken = new["episode_starts"], np.flatnonzero(new["source"] == "dagger")
    assert len(taken) == 2 and "the policy lifted it itself 0" in r.stdout      # 2 epochs lift nothing
    model, meta = C.load_policy(policy_pt, "04")
    env = C.make_env("Mug D", image_size=int(new["image_size"]), render=True)
    try:
        for e in taken:
            t0, ep = int(new["takeover_step"][e]), slice(starts[e], starts[e + 1])
            assert t0 >= 1
            C.policy_rollout(env, C.make_live_policy(model, meta), float(new["yaw"][e]), new["xy"][e], horizon=t0)
            assert np.allclose(env.sim.data.site_xpos[env.robots[0].eef_site_id["right"]], new["proprio"][starts[e], :3], atol=1e-6)
            assert new["object_pose"][ep][-1, 2] - new["object_pose"][ep][:, 2].min() > C.LIFT_SUCCESS_M - 0.02
    finally:
        env.close()
    user_error("04_train_bc.py", "--preset", "tiny", "--encoder", "cls", "--first-frame", "only", "--objects", "Mug D",
               "--demos", out, "--runs", runs, "--eval-rollouts", 0)


def test_existing_output_is_skipped_unless_forced(tiny_demos):
    out, _ = tiny_demos
    result = run_script("01_collect_demos.py", "--preset", "tiny", "--out", out)
    assert "exists, skipping" in result.stdout and "--force" in result.stdout


def test_unknown_object_lists_close_matches(tmp_path):
    line = user_error("01_collect_demos.py", "--objects", "Mug Q", "--out", str(tmp_path))
    assert "did you mean" in line and "'Mug B'" in line and "DVK_ASSETS" in line


def test_missing_assets_folder(tmp_path):
    line = user_error("01_collect_demos.py", "--preset", "tiny", "--out", tmp_path, env={"DVK_ASSETS": "/nonexistent/gso"})
    assert "DVK_ASSETS=/nonexistent/gso is not a directory" in line


def test_unwritable_output_dir(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    line = user_error("01_collect_demos.py", "--preset", "tiny", "--out", str(blocker / "demos"))
    assert "not writable" in line


def write_plate_folder(root: Path, size=(0.15, 0.15, 0.003)) -> Path:
    """A GSO-style folder holding one flat plate: too low for the finger pads above the table."""
    folder = root / "Flat_Plate"
    folder.mkdir(parents=True)
    hx, hy, hz = (v / 2 for v in size)
    verts = [(x, y, z) for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in verts) + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces)
    for name in ("model.obj", "model_collision_0.obj"):
        (folder / name).write_text(text)
    return folder


def test_object_without_a_pinch_ends_in_one_line(tmp_path):
    write_plate_folder(tmp_path / "assets")
    env = {"DVK_ASSETS": str(tmp_path / "assets")}
    line = user_error("01_collect_demos.py", "--objects", "Flat_Plate", "--demos", "1", "--out", tmp_path / "demos", env=env)
    assert "no top-down pinch of 'Flat_Plate'" in line and "7.3 cm" in line and "table" in line
    assert not (tmp_path / "demos").exists() or not list((tmp_path / "demos").glob("*.npz"))
    # the ceiling gives it 0 % and the same reason instead of failing
    run_script("01_collect_demos.py", "--ceiling", "--objects", "Flat_Plate", "--ceiling-yaws", "2",
               "--results", tmp_path / "r", env=env)
    entry = json.loads((tmp_path / "r" / "expert_ceiling.json").read_text())["Flat_Plate"]
    assert entry["rate"] == 0.0 and "no top-down pinch" in entry["reason"]
    # a smaller sweep (the tiny Quick start's) keeps a larger one already measured; a larger one replaces it
    for n, kept in ((1, 2), (3, 3)):
        run_script("01_collect_demos.py", "--ceiling", "--objects", "Flat_Plate", "--ceiling-yaws", n,
                   "--results", tmp_path / "r", env=env)
        entry = json.loads((tmp_path / "r" / "expert_ceiling.json").read_text())["Flat_Plate"]
        assert len(entry["yaws_deg"]) == kept, (n, entry["yaws_deg"])
    # without --results the tiny preset writes to results/tiny/, never over the committed results/
    run_script("01_collect_demos.py", "--ceiling", "--preset", "tiny", "--objects", "Flat_Plate", "--ceiling-yaws", 1,
               env=env, cwd=tmp_path)
    assert (tmp_path / "results" / "tiny" / "expert_ceiling.json").exists()
    assert not (tmp_path / "results" / "expert_ceiling.json").exists()


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    class Unsaveable:
        def __array__(self, *a, **k):
            raise RuntimeError("interrupted mid-write")
    with pytest.raises(RuntimeError):
        C.save_npz_atomic(tmp_path / "x.npz", good=np.zeros(3), bad=Unsaveable())
    assert list(tmp_path.iterdir()) == []
