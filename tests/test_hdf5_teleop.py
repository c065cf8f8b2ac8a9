"""Demonstration files (common.py "Demonstration files"): our npz <-> robomimic's HDF5 layout,
stages 02/04 on an .hdf5, the one-line errors of bad files, and keyboard teleoperation recorded
under a real X server (Xvfb) with real key events (xdotool) through robosuite's Keyboard device."""
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import common as C
from conftest import one_line_error, run_script

ROOT = Path(__file__).resolve().parents[1]
TINY = [C.folder_name(n) for n in C.PRESETS["tiny"]["objects"]]


@pytest.fixture(scope="module")
def exported(tiny_demos, tmp_path_factory):
    """The tiny demos copied to a folder of their own and exported by 01 --export-hdf5 (no recollection)."""
    src, _ = tiny_demos
    out = tmp_path_factory.mktemp("hdf5")
    for f in TINY:
        shutil.copy(src / f"{f}.npz", out / f"{f}.npz")
    r = run_script("01_collect_demos.py", "--preset", "tiny", "--out", out, "--export-hdf5")
    assert r.stdout.count("exists, skipping") == 2 and r.stdout.count("robomimic layout") == 2, r.stdout
    return out


def test_npz_hdf5_npz_is_lossless(exported):
    for f in TINY:
        a = C.load_npz(exported / f"{f}.npz", "01")
        b = C.load_hdf5(exported / f"{f}.hdf5")
        assert set(b) == set(a) | {"source"}                 # the tiny npz predates 'source': all scripted
        for k in a:
            assert b[k].dtype == a[k].dtype and b[k].shape == a[k].shape, k
            assert np.array_equal(a[k], b[k]), k
        assert list(b["source"]) == ["scripted"] * (len(a["episode_starts"]) - 1)


def test_layout_key_by_key(exported):
    """robomimic's documented layout, read with h5py."""
    for f in TINY:
        demo = C.load_npz(exported / f"{f}.npz", "01")
        starts, S = demo["episode_starts"], int(demo["image_size"])
        with h5py.File(exported / f"{f}.hdf5", "r") as h:
            env = json.loads(h["data"].attrs["env_args"])
            assert env["env_name"] == C.HDF5_ENV_NAME and env["type"] == 1
            kw = env["env_kwargs"]
            assert kw["object_name"] == f and kw["camera_view"] == "front" and kw["camera_names"] == [C.CAMERA_NAME] and kw["camera_heights"] == S
            assert kw["control_freq"] == C.CONTROL_HZ and kw["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSITION"
            assert int(h["data"].attrs["total"]) == starts[-1]
            names = sorted(h["data"], key=lambda k: int(k[5:]))
            assert names == [f"demo_{e}" for e in range(len(starts) - 1)]
            for e, name in enumerate(names):
                g, T = h["data"][name], int(starts[e + 1] - starts[e])
                assert g.attrs["num_samples"] == T
                img = g[f"obs/{C.CAMERA_NAME}_image"]
                assert img.dtype == np.uint8 and img.shape == (T, S, S, 3)
                assert np.array_equal(img[()], demo["images"][starts[e]:starts[e + 1]])   # upright, as robomimic stores
                for key, d in C.PROPRIO_KEYS:
                    assert g[f"obs/{key}"].shape == (T, d) and g[f"next_obs/{key}"].shape == (T, d)
                np.testing.assert_array_equal(g["obs/robot0_eef_pos"][()], demo["proprio"][starts[e]:starts[e + 1], :3])
                np.testing.assert_array_equal(g["next_obs/robot0_eef_pos"][:-1], g["obs/robot0_eef_pos"][1:])
                assert g["actions"].shape == (T, 4) and g["rewards"].shape == (T,) and g["dones"].shape == (T,)
                assert g["dones"][-1] == 1 and g["dones"][()].sum() == 1
            train = [n.decode() for n in h["mask/train"][()]]
            valid = [n.decode() for n in h["mask/valid"][()]]
            assert sorted(train + valid) == sorted(names) and not set(train) & set(valid) and len(valid) == 1


def test_reads_with_robomimics_sequence_dataset(exported):
    pytest.importorskip("robomimic", reason="robomimic is not installed (.ci/run: pip install --no-deps robomimic)")
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    low_dim = [k for k, _ in C.PROPRIO_KEYS]
    image = f"{C.CAMERA_NAME}_image"
    ObsUtils.initialize_obs_modality_mapping_from_dict({"low_dim": low_dim, "rgb": [image]})
    f = TINY[0]
    demo = C.load_npz(exported / f"{f}.npz", "01")
    for split in ("train", "valid"):
        ds = SequenceDataset(hdf5_path=str(exported / f"{f}.hdf5"), obs_keys=[image, *low_dim],
                             dataset_keys=["actions", "rewards", "dones"], seq_length=10, hdf5_cache_mode="low_dim",
                             filter_by_attribute=split)
        assert ds.n_demos == 1
        e = int(ds.demos[0][5:])
        s, t = demo["episode_starts"][e], demo["episode_starts"][e + 1]
        assert len(ds) == t - s
        item = ds[3]                                    # frames 3..12 of that demo
        np.testing.assert_array_equal(item["obs"][image], demo["images"][s + 3:s + 13])
        np.testing.assert_array_equal(item["obs"]["robot0_eef_quat"], demo["proprio"][s + 3:s + 13, 3:7])
        np.testing.assert_array_equal(item["actions"], demo["actions"][s + 3:s + 13])


def _copy(src: Path, dst: Path, edit) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as h:
        edit(h)
    return dst


def _other_env(h):
    args = json.loads(h["data"].attrs["env_args"])
    args["env_name"] = "Lift"
    h["data"].attrs["env_args"] = json.dumps(args)


BAD_FILES = {   # file edit -> words the one line must contain
    "other env": (_other_env, ["env 'Lift'", C.HDF5_ENV_NAME]),
    "missing eef quat": (lambda h: h.__delitem__("data/demo_1/obs/robot0_eef_quat"), ["data/demo_1 lacks obs/robot0_eef_quat"]),
    "missing image": (lambda h: h.__delitem__(f"data/demo_0/obs/{C.CAMERA_NAME}_image"), [f"lacks obs/{C.CAMERA_NAME}_image"]),
    "missing num_samples": (lambda h: h["data/demo_0"].attrs.__delitem__("num_samples"), ["lacks attrs['num_samples']"]),
    "missing env_args": (lambda h: h["data"].attrs.__delitem__("env_args"), ["lacks data.attrs['env_args']"]),
    "short actions": (lambda h: (h["data/demo_0"].__delitem__("actions"),
                                 h["data/demo_0"].create_dataset("actions", data=np.zeros((3, 4)))), ["actions (3, 4)"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_hdf5_gives_one_line(exported, tmp_path, case):
    edit, words = BAD_FILES[case]
    bad = _copy(exported / f"{TINY[0]}.hdf5", tmp_path / "bad.hdf5", edit)
    for script, out in (("02_extract_features.py", "--out"), ("04_train_bc.py", "--runs")):
        line = one_line_error(run_script(script, "--preset", "tiny", "--demos", bad, out, tmp_path / "o", ok=False))
        assert str(bad) in line and all(w in line for w in words), line
    assert not (tmp_path / "o").exists()                 # it ended before writing anything


def test_not_hdf5_wrong_object_and_missing(exported, tmp_path):
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not an hdf5 file")
    assert "is not an HDF5 file" in one_line_error(run_script("02_extract_features.py", "--demos", junk, ok=False))
    line = one_line_error(run_script("02_extract_features.py", "--demos", exported / f"{TINY[0]}.hdf5",
                                     "--objects", "Pan", ok=False))
    assert "holds demos of 'Mug D' only" in line
    line = one_line_error(run_script("04_train_bc.py", "--demos", tmp_path / "none.hdf5", ok=False))
    assert "none.hdf5 not found" in line and "--export-hdf5" in line


def test_stage_02_on_hdf5_equals_npz(exported, tmp_path):
    """The features of the HDF5 file are those of the npz it came from (same frames, same ViT)."""
    f = TINY[1]
    run_script("02_extract_features.py", "--preset", "tiny", "--objects", "Screwdriver", "--demos", exported,
               "--out", tmp_path / "from_npz", "--threads", 1)
    run_script("02_extract_features.py", "--preset", "tiny", "--demos", exported / f"{f}.hdf5",
               "--out", tmp_path / "from_hdf5", "--threads", 1)
    a = C.load_npz(tmp_path / "from_npz" / f"{f}.npz", "02")
    b = C.load_npz(tmp_path / "from_hdf5" / f"{f}.npz", "02")
    assert int(b["frames"]) == int(a["frames"]) > 100
    for k in ("keys", "saliency", "cls", "episode_starts"):
        np.testing.assert_array_equal(a[k], b[k])


# --- keyboard teleoperation under Xvfb ----------------------------------------------------------

KEYS = {(0, -1): "Up", (0, +1): "Down", (1, -1): "Left", (1, +1): "Right", (2, -1): "period", (2, +1): "semicolon"}
SENSITIVITY = 0.1     # one key press = one step at 0.005 m x 75 = 0.375 of OSC_POSITION's 5 cm
TITLE = re.compile(r"step (\d+)/\d+ yaw (\d+) eef ([-+.\d]+) ([-+.\d]+) ([-+.\d]+) gripper (\w+)")


def _pan_grasp(episode: int):
    """A seed whose teleop placement of the pan (episode index `episode`) has its handle across the
    fingers' closing axis and a grasp with the gripper fully open (the keyboard only opens or
    closes), and the eef target of that grasp: the test's 'person' knows where to go."""
    env = C.make_env("Pan", render=False)
    solid = C.voxelize(env.geometry)
    for seed in range(40):
        yaw, xy = C.teleop_placement(seed, episode)
        if abs(np.cos(yaw)) < 0.9:
            continue
        env.set_next_placement(yaw, xy)
        env.reset()
        pos, quat = env.object_pose()
        c, s = np.cos(C.yaw_of(quat)), np.sin(C.yaw_of(quat))
        on_handle = lambda p: c * p[0] + s * p[1] > 0.07      # the pan's handle: object x > 7 cm
        grasps = [g for g in C.grasp_candidates(solid, C.yaw_of(quat)) if g.level == -1.0 and on_handle(g.point)]
        if grasps:
            env.close()
            return seed, yaw, pos + max(grasps, key=lambda g: g.clearance).point
    raise AssertionError("no seed gives an open-gripper pan grasp")


def need_x():
    if not (shutil.which("Xvfb") and shutil.which("xdotool")):
        pytest.skip("needs Xvfb and xdotool (apt-get install xvfb xdotool)")


@contextlib.contextmanager
def xvfb():
    """A real X server on a free display; yields its name (":N")."""
    need_x()
    server = subprocess.Popen(["Xvfb", "-displayfd", "1", "-screen", "0", "800x600x24", "-nolisten", "tcp"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        yield ":" + server.stdout.readline().strip()
    finally:
        server.kill()
        server.wait()


def _xdo(display, *args) -> str:
    return subprocess.run(["xdotool", *args], env={**os.environ, "DISPLAY": display}, capture_output=True,
                          text=True, timeout=10).stdout.strip()


def drive_pan(display: str, teleop, target: np.ndarray):
    """The 'person': reads the window title each control step and presses one key toward the goal:
    above the handle, down to it, close (space), lift. Returns the output, keys sent and yaws seen."""
    deadline, window = time.time() + 300, ""
    while not window and time.time() < deadline and teleop.poll() is None:
        window = _xdo(display, "search", "--name", C.TELEOP_TITLE).split("\n")[0]
        time.sleep(0.5)
    assert window, "no teleop window appeared"
    phase, last_step, closed_at, presses, yaws, tol = "hover", -1, None, {}, set(), 0.003
    while teleop.poll() is None and time.time() < deadline:
        m = TITLE.search(_xdo(display, "getwindowname", window))
        if not m or int(m[1]) == last_step:
            time.sleep(0.01)
            continue
        step, eef = int(m[1]), np.array([float(m[3]), float(m[4]), float(m[5])])
        last_step = step
        yaws.add(int(m[2]))
        if phase == "hover":
            err = target + [0, 0, 0.10] - eef
            err[2] *= abs(err[2]) > 0.03
            phase = "descend" if np.all(np.abs(err[:2]) < tol) else phase
        if phase == "descend":
            err = target - eef
            if np.all(np.abs(err) < tol):
                phase, closed_at = "close", step
                _xdo(display, "key", "space")
        if phase == "close":
            err = np.zeros(3)
            phase = "lift" if step - closed_at > 15 else phase
        if phase == "lift":
            err = np.array([0.0, 0.0, 1.0])
        i = int(np.argmax(np.abs(err)))
        if abs(err[i]) > (tol if phase != "lift" else 0):
            key = KEYS[(i, int(np.sign(err[i])))]
            _xdo(display, "key", key)
            presses[key] = presses.get(key, 0) + 1
    if teleop.poll() is None:                           # out of time: stop it, keep its output for the message
        teleop.kill()
    out, _ = teleop.communicate(timeout=60)
    return out, presses, yaws


@pytest.fixture(scope="module")
def teleop_pan(tmp_path_factory):
    """One scripted pan demo (01 --objects Pan --demos 1), then one pan episode driven by keys:
    01 --teleop keyboard under Xvfb, the keys sent by xdotool from what the window title shows."""
    need_x()
    tmp = tmp_path_factory.mktemp("teleop")
    demos = tmp / "demos"
    run_script("01_collect_demos.py", "--preset", "tiny", "--objects", "Pan", "--demos", 1, "--out", demos)
    seed, yaw, target = _pan_grasp(episode=1)          # episode 0 of the file is the scripted one
    with xvfb() as display:
        teleop = subprocess.Popen([sys.executable, str(ROOT / "01_collect_demos.py"), "--teleop", "keyboard",
                                   "--objects", "Pan", "--demos", "1", "--out", str(demos), "--seed", str(seed),
                                   "--teleop-sensitivity", str(SENSITIVITY)], cwd=ROOT, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "DISPLAY": display})
        try:
            out, presses, yaws = drive_pan(display, teleop, target)
        finally:
            if teleop.poll() is None:                   # out of time or a failed assertion: stop it
                teleop.kill()
                teleop.wait()
    assert teleop.returncode == 0, out[-3000:]
    return dict(demos=demos, out=out, presses=presses, yaw=yaw, yaws=yaws, tmp=tmp)


def test_keyboard_teleop_records_a_real_episode(teleop_pan):
    out, presses, yaw = teleop_pan["out"], teleop_pan["presses"], teleop_pan["yaw"]
    assert "saved demo 1/1" in out and "2 demos, 1 teleop" in out, out[-3000:]
    assert teleop_pan["yaws"] == {round(np.degrees(yaw))}                # the placement the test planned for
    assert all(presses.get(k, 0) > 0 for k in ("period", "semicolon")), presses
    demo = C.load_npz(teleop_pan["demos"] / f"{C.folder_name('Pan')}.npz", "01")
    assert list(demo["source"]) == ["scripted", "teleop"]
    s, t = demo["episode_starts"][1], demo["episode_starts"][2]
    act, eef_z = demo["actions"][s:t], demo["proprio"][s:t, 2]
    assert t - s > 30 and demo["images"].shape[1:] == (96, 96, 3)                 # the file's camera size
    # keyboard actions: +-0.375 on an axis per key press in that step (two presses in one step: 0.75),
    # zero between presses; every press the test sent reached the recording (bar the last few after the
    # lift, when the episode had ended); the gripper toggled once
    mag = np.abs(act[:, :3])
    assert np.isin(np.round(mag, 3), [0.0, 0.375, 0.75, 1.0]).all()
    sent, recorded = sum(n for k, n in presses.items()), int(np.round(mag / 0.375).sum())
    assert sent - 5 <= recorded <= sent, (sent, recorded)
    assert act[0, 3] == -1.0 and act[-1, 3] == 1.0 and (np.diff(act[:, 3]) != 0).sum() == 1
    assert eef_z[-1] - eef_z.min() > 0.08                                          # it lifted the pan
    assert demo["yaw"][1] == pytest.approx(yaw) and np.isnan(demo["grasp_point"][1]).all()
    assert demo["images"][s:t].std() > 10


def test_mixed_sources_export_and_train(teleop_pan):
    """The scripted + teleop file exports with its sources, and stages 02 -> 03 -> 04 run on the .hdf5."""
    demos, tmp = teleop_pan["demos"], teleop_pan["tmp"]
    h5 = tmp / "pan.hdf5"
    r = run_script("01_collect_demos.py", "--objects", "Pan", "--out", demos, "--export-hdf5", h5)
    assert "2 demos (1 scripted, 1 teleop)" in r.stdout
    demo, back = C.load_npz(demos / f"{C.folder_name('Pan')}.npz", "01"), C.load_hdf5(h5)
    assert list(back["source"]) == ["scripted", "teleop"]
    for k in demo:
        np.testing.assert_array_equal(back[k], demo[k])
    feats = tmp / "features"
    run_script("02_extract_features.py", "--preset", "tiny", "--demos", h5, "--out", feats, "--threads", 1)
    run_script("03_cluster_references.py", "--preset", "tiny", "--objects", "Pan", "--features", feats, "--demos", h5,
               "--out", feats / "references.npz")
    r = run_script("04_train_bc.py", "--preset", "tiny", "--demos", h5, "--features", feats, "--references",
                   feats / "references.npz", "--runs", tmp / "runs", "--name", "mixed", "--eval-rollouts", 0)
    T = int(demo["episode_starts"][-1])
    assert f"{T} frames (2 episodes) of Pan" in r.stdout, r.stdout
    log = [json.loads(line) for line in (tmp / "runs" / "mixed" / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 20 and log[-1]["loss"] < log[0]["loss"]
    assert (tmp / "runs" / "mixed" / "policy.pt").exists()


def test_teleop_without_display_is_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    r = subprocess.run([sys.executable, str(ROOT / "01_collect_demos.py"), "--teleop", "keyboard", "--objects", "Pan",
                        "--out", tmp_path], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert "DISPLAY is unset" in one_line_error(r)
    r = run_script("01_collect_demos.py", "--teleop", "keyboard", "--out", tmp_path, ok=False)
    assert "one object at a time" in one_line_error(r)


def test_spacemouse_without_device_is_one_line(tmp_path):
    with xvfb() as display:
        r = subprocess.run([sys.executable, str(ROOT / "01_collect_demos.py"), "--teleop", "spacemouse", "--objects",
                            "Pan", "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                           env={**os.environ, "DISPLAY": display}, timeout=300)
    line = one_line_error(r)
    assert line.startswith("error: --teleop spacemouse: ") and ("hid" in line or "SpaceMouse" in line), line
    assert not list(tmp_path.iterdir())                 # nothing written


def test_merge_keeps_both_files_and_refuses_another_object(exported):
    """merge_demos (what a teleop episode goes through): episodes and per-episode fields follow
    each other; another object or camera size is refused in one line."""
    a = C.load_npz(exported / f"{TINY[0]}.npz", "01")
    b = C.load_hdf5(exported / f"{TINY[0]}.hdf5")          # has 'source'; a does not
    m = C.merge_demos(a, b)
    Ea, T = len(a["episode_starts"]) - 1, len(a["actions"])
    assert len(m["episode_starts"]) - 1 == 2 * Ea and m["episode_starts"][-1] == 2 * T
    np.testing.assert_array_equal(m["images"][T:], a["images"])
    np.testing.assert_array_equal(m["grasp_point"], np.concatenate([a["grasp_point"]] * 2))
    assert list(m["source"]) == ["scripted"] * (2 * Ea)
    with pytest.raises(C.DVKError, match="cannot add Craftsman"):
        C.merge_demos(a, C.load_npz(exported / f"{TINY[1]}.npz", "01"))


def test_export_path_needs_one_object(exported, tmp_path):
    r = run_script("01_collect_demos.py", "--preset", "tiny", "--out", exported, "--export-hdf5", tmp_path / "x.hdf5", ok=False)
    assert "names one file but there are 2 objects" in one_line_error(r)
