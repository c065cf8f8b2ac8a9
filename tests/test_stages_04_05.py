"""Stages 04-05: BC training, the closed-loop harness, the benchmark outputs and the user errors.

The chain 01 -> 05 runs once at --preset tiny into a temporary folder (session fixture `chain`, conftest.py).
"""
import json
import re

import numpy as np
import pytest

import common as C
from conftest import one_line_error, run_script as run


def test_bc_loss_goes_down(chain):
    """Tiny run (20 epochs x 25 Adam steps on 2 x 2 demos): the MSE of eq. 3 drops >= 10x
    (measured 66x: 0.19 -> 0.003)."""
    log = [json.loads(l) for l in (chain["runs"] / "inter_dvk-mlp_s0" / "train_log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log] == list(range(1, 21))
    assert log[0]["loss"] / log[-1]["loss"] >= 10, (log[0]["loss"], log[-1]["loss"])
    per = log[-1]["success_per_object"]                                          # the rollout check ran
    assert set(per) == set(C.PRESETS["tiny"]["objects"]) and log[-1]["success"] == np.mean(list(per.values()))


def test_policy_file_holds_what_evaluation_needs(chain):
    model, meta = C.load_policy(chain["runs"] / "inter_dvk-mlp_s0" / "policy.pt", "04")
    refs = np.load(chain["features"] / "references.npz")
    assert meta["backbone"] == str(refs["backbone"]) and meta["vit_image_size"] == 112
    assert meta["camera_image_size"] == 96 and meta["camera"] == "front" and meta["in_dim"] == 2 * len(refs["reference_features"]) + 9
    assert np.allclose(meta["references"].numpy(), refs["reference_features"])
    assert meta["train_objects"] == ["Room_Essentials_Mug_White_Yellow", "Craftsman_Grip_Screwdriver_Phillips_Cushion"]
    assert float(model.in_std.min()) > 0 and meta["config"]["epochs"] == 20
    assert meta["method"] == "dvk-mlp" and model.spec["encoder"] == "dvk" and model.spec["state_dim"] == meta["in_dim"] - 9


def test_tiny_benchmark_outputs_and_json_matches_table(chain):
    res = chain["results"]
    data = json.loads((res / "inter_dvk-mlp.json").read_text())
    table = (res / "inter_dvk-mlp.md").read_text()
    assert (res / "inter_dvk-mlp_box.png").stat().st_size > 1000
    strips = sorted(p.name for p in (res / "inter_dvk-mlp").iterdir())
    assert len([s for s in strips if s.endswith(".gif")]) == 3 and len([s for s in strips if s.endswith(".png")]) == 3
    ceiling = json.loads((res / "expert_ceiling.json").read_text())
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4 and cells[0] in ("Train", "Test"):
            rows[cells[1]] = cells
    assert set(rows) == {"Mug D", "Screwdriver", "Mug A", "Kidcup"}
    for key, e in data["objects"].items():
        cells = rows[e["name"]]
        if e["name"] == "Kidcup":
            assert "missing" in e and cells[2].startswith("missing")
            continue
        k = sum(r["success"] for r in e["seeds"]["0"])
        lo, hi = C.wilson(k, 2)
        assert len(e["seeds"]["0"]) == 2 and all(0 < r["steps"] <= 30 for r in e["seeds"]["0"])
        assert cells[2] == f"{50.0 * k:.1f} ({k}/2, {100 * lo:.0f}-{100 * hi:.0f})"
        if e["role"] == "train":        # the expert ceiling sits beside every training object
            assert cells[3] == f"{100 * ceiling[e['folder']]['rate']:.1f} (2 yaws)", cells
        else:
            assert cells[3] == "not measured"          # Mug A: the expert can grasp it, not swept here
    assert rows["Kidcup"][3] == "n/a (no asset)"        # no GSO object exists for it
    lifts = sum(r["success"] for e in data["objects"].values() if e["role"] == "train" for r in e["seeds"]["0"])
    lo, hi = C.wilson(lifts, 4)                     # the average pools the 2 x 2 rollouts
    assert f"| Train Avg. | (2 objects) | {25.0 * lifts:.1f} ({lifts}/4, {100 * lo:.0f}-{100 * hi:.0f}) |" in table
    assert "| Out-Of-Distribution Avg. | (1 object) |" in table
    assert "Missing (not evaluated, not in the averages): Kidcup." in table


def test_rerun_skips_finished_objects(chain):
    r = run("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", chain["results"])
    assert r.stdout.count("already evaluated, skipping") == 3


def test_expert_through_the_harness_reproduces_its_ceiling(tmp_path):
    """The harness (placement, reset, lockstep stepping, success check) run with the scripted expert
    as the policy gives, yaw by yaw, the expert's own ceiling on Mug D (4 yaws: 0, 90, 180, 270;
    the rim pinch lifts it at all four)."""
    run("01_collect_demos.py", "--ceiling", "--objects", "Mug D", "--ceiling-yaws", 4, "--results", tmp_path)
    run("05_evaluate.py", "--expert", "--objects", "Mug D", "--rollouts", 4, "--horizon", 200, "--results", tmp_path)
    ceiling = json.loads((tmp_path / "expert_ceiling.json").read_text())["Room_Essentials_Mug_White_Yellow"]
    got = json.loads((tmp_path / "expert.json").read_text())["objects"]["expert/Room_Essentials_Mug_White_Yellow"]
    rollouts = got["seeds"]["0"]
    assert [r["yaw_deg"] for r in rollouts] == ceiling["yaws_deg"]
    assert [r["success"] for r in rollouts] == ceiling["success"]
    assert sum(ceiling["success"]) >= 3
    k = sum(ceiling["success"])
    lo, hi = C.wilson(k, 4)
    assert f"| Train | Mug D | {100 * ceiling['rate']:.1f} ({k}/4, {100 * lo:.0f}-{100 * hi:.0f}) | " \
           f"{100 * ceiling['rate']:.1f} (4 yaws) |" in (tmp_path / "expert.md").read_text()


def test_evaluating_before_training(tmp_path):
    r = run("05_evaluate.py", "--preset", "tiny", "--runs", tmp_path / "none", "--results", tmp_path, ok=False)
    one_line_error(r, "policy.pt not found", "04_train_bc.py")


def test_unknown_test_object(chain, tmp_path):
    r = run("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", tmp_path,
            "--objects", "Mug Zz", ok=False)
    one_line_error(r, "'Mug Zz'", "not found")


def test_policy_from_another_reference_set(chain, tmp_path):
    refs = dict(np.load(chain["features"] / "references.npz"))
    refs["reference_features"] = refs["reference_features"][::-1].copy()
    np.savez(tmp_path / "other.npz", **refs)
    r = run("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", tmp_path,
            "--references", tmp_path / "other.npz", ok=False)
    one_line_error(r, "another backbone / reference set")


def test_training_on_features_of_another_backbone(chain, tmp_path):
    refs = dict(np.load(chain["features"] / "references.npz"))
    refs["backbone"] = np.str_("dino_vits8")
    np.savez(tmp_path / "refs_s8.npz", **refs)
    r = run("04_train_bc.py", "--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
            "--references", tmp_path / "refs_s8.npz", "--runs", tmp_path, ok=False)
    one_line_error(r, "dinov2_vits14_imgfocus", "dino_vits8", "re-extract or re-cluster")


def test_cls_training_on_objects_of_two_backbones(chain, tmp_path):
    """[CLS]-MLP reads no references: the first object's features name the ViT, and an object
    extracted by another one ends in a line that asks to re-extract (there is nothing to re-cluster)."""
    feats = tmp_path / "features"
    feats.mkdir()
    for i, src in enumerate(sorted(chain["features"].glob("*.npz"))):
        if src.name == "references.npz":
            continue
        f = dict(np.load(src))
        if i:                                          # the second object: another backbone's features
            f["backbone"] = np.str_("dino_vits8")
        np.savez(feats / src.name, **f)
    r = run("04_train_bc.py", "--preset", "tiny", "--encoder", "cls", "--demos", chain["demos"], "--features", feats,
            "--references", tmp_path / "none.npz", "--runs", tmp_path, ok=False)
    line = one_line_error(r, "dinov2_vits14_imgfocus", "dino_vits8", "re-extract so they agree")
    assert "re-cluster" not in line


def test_intra_references_clustered_on_the_held_out_mug(chain, tmp_path):
    """The tiny references were clustered on Mug D and the screwdriver; fold 3 holds Mug D out, so
    training fold 3 on them would let the test mug choose the keypoints."""
    r = run("04_train_bc.py", "--preset", "tiny", "--benchmark", "intra", "--fold", 3, "--demos", chain["demos"],
            "--features", chain["features"], "--references", chain["features"] / "references.npz", "--runs", tmp_path,
            ok=False)
    one_line_error(r, "clustered on the held-out Mug D", "03_cluster_references.py --preset tiny --benchmark intra --fold 3")


def test_learning_rate_override(chain, tmp_path):
    """--lr reaches Adam: at 1e-7 the tiny run's loss hardly moves (the preset's 1e-3 drops it >= 10x,
    test_bc_loss_goes_down), and the policy records the rate it was trained with; a rate <= 0 is refused."""
    args = ("--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"], "--runs", tmp_path,
            "--eval-rollouts", "0")
    run("04_train_bc.py", *args, "--lr", "1e-7")
    log = [json.loads(l) for l in (tmp_path / "inter_dvk-mlp_s0" / "train_log.jsonl").read_text().splitlines()]
    assert log[0]["loss"] / log[-1]["loss"] < 1.5, (log[0]["loss"], log[-1]["loss"])
    assert C.load_policy(tmp_path / "inter_dvk-mlp_s0" / "policy.pt", "04")[1]["config"]["lr"] == 1e-7
    one_line_error(run("04_train_bc.py", *args, "--lr", "0", ok=False), "--lr", "positive")
