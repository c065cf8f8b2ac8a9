"""Envs in worker processes (common.EnvWorker, 05_evaluate.py --workers): the same rollouts as
in-process envs, errors that stay with their env, no process left behind."""
import json
import multiprocessing as mp
import os
import signal

import numpy as np
import pytest
import torch

import common as C
from conftest import run_script, user_error

OBJECT, CAMERA = "Mug D", 64          # small camera images: the test is about identity, not speed
YAWS = [0.0, 100.0, 160.0, 250.0, 20.0]


def dvk_policy(vit_image_size=112, m=20, seed=0):
    """The DVK policy with the real ViT, random unit references and an untrained MLP: its rollouts
    depend on every frame and keypoint as a trained one's do."""
    g = torch.Generator().manual_seed(seed)
    refs = torch.nn.functional.normalize(torch.randn(m, 384, generator=g), dim=1).numpy()     # m x 384
    torch.manual_seed(seed)
    model = C.BCPolicy({"encoder": "dvk", "head": "mlp", "state_dim": 2 * m, "hidden": [256, 256]}).eval()
    return C.LivePolicy(model, C.ViTStateEncoder("dvk", "dinov2_vits14_imgfocus", refs, vit_image_size))


class StandStill:
    """A policy that holds the arm still (the harness's policy interface, nothing else)."""
    def reset(self, slot, env, yaw): pass
    def begin(self, slot, env, obs): pass
    def act(self, obs_list, slots): return np.zeros((len(obs_list), 4), np.float32), None


def differences(a, b) -> list:
    """What differs between two lists of Rollouts (success, steps, error, every frame and keypoint)."""
    diffs = [f"{len(a)} != {len(b)} rollouts"] if len(a) != len(b) else []
    for ra, rb in zip(a, b):
        for f in ("yaw_deg", "success", "steps", "error"):
            if getattr(ra, f) != getattr(rb, f):
                diffs.append(f"yaw {ra.yaw_deg:g}: {f} {getattr(ra, f)!r} != {getattr(rb, f)!r}")
        for f in ("frames", "keypoints"):
            x, y = getattr(ra, f), getattr(rb, f)
            if len(x) != len(y) or any(not np.array_equal(p, q) for p, q in zip(x, y)):
                diffs.append(f"yaw {ra.yaw_deg:g}: {f} differ")
    return diffs


@pytest.fixture(scope="module")
def envs():
    local = [C.make_env(OBJECT, CAMERA, seed=i) for i in range(4)]
    with C.start_env_workers(OBJECT, CAMERA, 4) as remote:
        yield local, remote
    for e in local:
        e.close()


def test_expert_through_workers_matches_in_process(envs):
    """The expert rehearses its grasps through the proxies (a remote call per env method) and then
    acts step by step: same successes, steps and frames, pipelined (the dvk test covers unpipelined)."""
    local, remote = envs
    yaws = YAWS[:4]
    ref = C.run_lockstep(local, C.ExpertPolicy(local), yaws, C.HORIZON, record=len(yaws))
    assert sum(r.success for r in ref) >= 2 and not any(r.error for r in ref)   # a real task, not all-fail
    got = C.run_lockstep(remote, C.ExpertPolicy(remote), yaws, C.HORIZON, record=len(yaws), pipeline=True)
    assert differences(ref, got) == []


def test_dvk_policy_through_workers_matches_in_process(envs):
    """Same frames -> same keypoints -> same actions, whatever the batching: the bf16 ViT and the
    head give a frame the same numbers alone or in a batch, so 4 envs in process, 1 env at a time,
    4 workers and 4 workers pipelined (ViT batches of 2) roll out identically (05's --envs,
    --workers and --pipeline cannot change a result)."""
    local, remote = envs
    policy, horizon = dvk_policy(), 12
    ref = C.run_lockstep(local, policy, YAWS, horizon, record=len(YAWS))
    assert all(r.steps == horizon and len(r.keypoints) == horizon for r in ref)
    assert differences(ref, C.run_lockstep(remote, policy, YAWS, horizon, record=len(YAWS))) == []
    assert differences(ref, C.run_lockstep(local[:1], policy, YAWS, horizon, record=len(YAWS))) == []
    got = C.run_lockstep(remote, policy, YAWS, horizon, record=len(YAWS), pipeline=True)
    assert differences(ref, got) == []


def test_worker_errors_stay_with_their_env():
    bad = np.zeros(3, np.float32)                                   # wrong action size
    local = C.make_env(OBJECT, CAMERA)
    local.reset()
    with pytest.raises(Exception) as want:
        local.step(bad)
    local.close()
    with C.start_env_workers(OBJECT, CAMERA, 2) as ws:
        for w in ws:
            w.set_next_placement(0.0)
            w.reset()
        ws[0].step_async(bad)
        ws[1].step_async(np.zeros(4, np.float32))
        with pytest.raises(type(want.value)) as got:
            ws[0].step_wait()
        assert str(got.value) == str(want.value)                     # the worker's own exception
        assert "robot0_eef_pos" in ws[1].step_wait()[0]              # the other env stepped
        assert "robot0_eef_pos" in ws[0].step(np.zeros(4, np.float32))[0]   # still usable

        pid0 = ws[0].pid
        os.kill(pid0, signal.SIGKILL)
        with pytest.raises(C.WorkerError, match="died"):
            ws[0].step(np.zeros(4, np.float32))
        assert "robot0_eef_pos" in ws[1].step(np.zeros(4, np.float32))[0]
        rollouts = C.run_lockstep(ws, StandStill(), [0.0], 3)          # its reset() restarts the dead one
        assert ws[0].pid != pid0 and rollouts[0].steps == 3 and rollouts[0].error is None
        pids = [pid0] + [w.pid for w in ws]
    assert not [p for p in mp.active_children() if p.pid in pids]
    assert not any(os.path.exists(f"/proc/{p}") for p in pids)      # exited and reaped: no zombies


def test_05_with_workers_gives_the_same_results(chain, tmp_path):
    """The tiny benchmark's evaluation again, envs in worker processes: every rollout the same."""
    run_script("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", tmp_path, "--workers")
    want = json.loads((chain["results"] / "inter_dvk-mlp.json").read_text())["objects"]
    got = json.loads((tmp_path / "inter_dvk-mlp.json").read_text())["objects"]
    assert got.keys() == want.keys() and sum("seeds" in e for e in want.values()) == 3
    for key, e in want.items():
        assert got[key].get("seeds") == e.get("seeds") and got[key].get("missing") == e.get("missing"), key
    assert all(e["timing"]["workers"] for e in got.values() if "timing" in e)


def test_pipeline_needs_workers(chain, tmp_path):
    line = user_error("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", tmp_path, "--pipeline")
    assert line == "error: --pipeline alternates worker processes: add --workers"
