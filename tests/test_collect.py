"""Stage 01 end to end at the tiny preset: well-formed demo files whose episodes lift the object,
and one clear line (exit 2, no traceback) for each error a user can cause."""
import json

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
        assert (out / f"{folder}_contact.png").exists()
        assert f"{C.display_name(folder)}:" in result.stdout and "attempts" in result.stdout
    assert not list(out.glob("*.tmp*")), "temporary files left behind"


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


def test_untrained_object_has_no_expert(tmp_path):
    line = user_error("01_collect_demos.py", "--objects", "Bell", "--demos", "1", "--out", str(tmp_path))
    assert "no handle" in line
    assert not list(tmp_path.glob("*.npz"))


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    class Unsaveable:
        def __array__(self, *a, **k):
            raise RuntimeError("interrupted mid-write")
    with pytest.raises(RuntimeError):
        C.save_npz_atomic(tmp_path / "x.npz", good=np.zeros(3), bad=Unsaveable())
    assert list(tmp_path.iterdir()) == []
