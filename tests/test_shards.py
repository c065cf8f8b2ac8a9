"""Shards and resume (common.py "Shards and resume"): --shard i/n splits a stage's work into
disjoint parts whose merged results equal an unsharded run, interrupted runs (--stop-after, as a
time limit would) continue to the same files, same-seed demos are byte-identical, and the matmul
dtype is an option recorded in the outputs. Uses the tiny chain (conftest.py: `chain`)."""
import json
import os
import shutil
import time
import zipfile

import numpy as np
import pytest
import torch

import common as C
from conftest import one_line_error, run_script as run

TINY_FOLDERS = [C.folder_name(n) for n in C.PRESETS["tiny"]["objects"]]     # Mug D, Screwdriver


def test_shards_are_disjoint_and_cover_the_work():
    assert C.parse_shard("2/4") == (2, 4) and C.parse_shard(" 1 / 1 ") == (1, 1)
    for bad in ("0/4", "5/4", "2", "a/b", "-1/2"):
        with pytest.raises(Exception, match="--shard takes I/N"):
            C.parse_shard(bad)
    units = C.rollout_units(["a", "b", "c"], [0, 1], 5)                       # 3 objects x 2 seeds x 5 yaws
    parts = [C.shard_of(units, (i, 4)) for i in range(1, 5)]
    assert [len(p) for p in parts] == [8, 8, 7, 7]
    assert sorted(k for p in parts for k, _ in p) == list(range(30))         # disjoint, every unit once
    assert parts[1][0] == (1, ("a", 0, 1)) and parts[1][1] == (5, ("a", 1, 0))
    assert [C.yaw_index(y, 7) for y in C.even_yaws(7)] == list(range(7))


def test_train_rollouts_are_every_kth_test_yaw_and_complete_the_table(tmp_path):
    """05 --rollouts 4 --train-rollouts 2: the training object runs yaws 0 and 180 of the test
    object's 0, 90, 180, 270; the merge calls it complete with those two (and keeps more where an
    earlier run did them), while the test object with two is still incomplete."""
    units = C.rollout_units(["train", "test"], [0], 4, {"train": C.rollout_stride(4, 2)})
    assert units == [("train", 0, 0), ("train", 0, 2), ("test", 0, 0), ("test", 0, 1), ("test", 0, 2), ("test", 0, 3)]
    assert C.rollout_stride(20, 10) == 2 and C.rollout_stride(20, None) == 1 == C.rollout_stride(20, 20)
    for bad in (3, 0, 5):
        with pytest.raises(C.DVKError, match="must divide --rollouts 4"):
            C.rollout_stride(4, bad)
    header = dict(benchmark="intra", method="dvk-mlp", preset="cpu", rollouts=4, horizon=200, seeds=[0, 1],
                  train_rollouts=2)
    plan = {k: dict(name=k, folder=k, group="fold0", role=k) for k in ("train", "test")}
    part = C.ShardPart(tmp_path / "intra_dvk-mlp.json", (1, 1), header, fresh=True)
    yaws = C.even_yaws(4)
    part.add("train", plan["train"], 0, [dict(yaw_deg=y, success=True, steps=50) for y in yaws])  # all 4 (earlier run)
    part.add("train", plan["train"], 1, [dict(yaw_deg=yaws[j], success=j == 0, steps=60) for j in (0, 2)])
    part.add("test", plan["test"], 0, [dict(yaw_deg=yaws[j], success=False, steps=200) for j in (0, 2)])
    got = C.merge_results(tmp_path / "intra_dvk-mlp.json", header, plan)["objects"]
    assert "incomplete" not in got["train"] and [len(got["train"]["seeds"][s]) for s in "01"] == [4, 2]
    assert C.rate_of(got["train"]).k == 5 and C.rate_of(got["train"]).n == 6
    assert got["test"]["incomplete"] == "2 of 8 rollouts"
    C.write_table(tmp_path / "t.md", C.merge_results(tmp_path / "intra_dvk-mlp.json", header, plan), {})
    assert "2 on the training objects, every 2nd of those yaws" in (tmp_path / "t.md").read_text()


def test_folds_with_different_seeds_are_complete_and_averaged_by_object(tmp_path):
    """Intra fold 0 evaluated with seeds 0-1 earlier, fold 1 now with seed 0 only: both folds'
    mugs are complete (fold 1 is not waiting for a seed 1 nobody asked of it), and the average
    is the mean of the mugs' means (the seeds do not line up, so no std), lifts pooled."""
    json_path = tmp_path / "intra_dvk-mlp.json"
    header = dict(benchmark="intra", method="dvk-mlp", preset="cpu", rollouts=2, horizon=200, seeds=[0, 1])
    fold0 = {"fold0/a": dict(name="Mug A", folder="a", group="fold0", role="test")}
    part = C.ShardPart(json_path, (1, 1), header, fresh=True)
    for seed, wins in ((0, [True, True]), (1, [True, False])):
        part.add("fold0/a", fold0["fold0/a"], seed, [dict(yaw_deg=y, success=w, steps=9) for y, w in zip((0.0, 180.0), wins)])
    C.merge_results(json_path, header, fold0)
    fold1 = {"fold1/b": dict(name="Mug B", folder="b", group="fold1", role="test")}
    header1 = dict(header, seeds=[0])
    with pytest.raises(C.DVKError, match="another 05_evaluate.py is writing .*shard1of1.json"):
        C.ShardPart(json_path, (1, 1), header1, fresh=False)      # a second writer of the same part, at once
    del part                                                       # the first run ends: its lock goes with it
    part = C.ShardPart(json_path, (1, 1), header1, fresh=False)
    part.add("fold1/b", fold1["fold1/b"], 0, [dict(yaw_deg=y, success=False, steps=200) for y in (0.0, 180.0)])
    got = C.merge_results(json_path, header1, fold1)
    assert not [k for k, e in got["objects"].items() if "incomplete" in e], got["objects"]
    avg = C.role_averages(got)["test"]
    assert (avg.k, avg.n) == (3, 6) and avg.mean == pytest.approx((0.75 + 0.0) / 2) and len(avg.seeds) == 1
    listed = {"fold2/c": dict(name="Mug C", folder="c", group="fold2", role="test")}   # an earlier run's plan only
    C.merge_results(json_path, header1, listed)
    got = C.merge_results(json_path, header1, fold1)["objects"]                  # not asked now, no rollouts
    assert got["fold2/c"]["incomplete"] == "0 of 4 rollouts" and not C.counted(got["fold2/c"])
    header2 = dict(header, seeds=[0, 1])          # asking fold 1 for seeds 0 and 1: seed 1 is still to run
    got = C.merge_results(json_path, header2, fold1)["objects"]["fold1/b"]
    assert got["incomplete"] == "2 of 4 rollouts" and got["complete_seeds"] == [0] and C.counted(got)


def test_a_seed_still_running_keeps_the_finished_seeds_in_the_tables(tmp_path):
    """Scratch-MLP's seed 1 is part-rolled-out on the test object b (1 of its 2 yaws) and not begun
    on c, whose seed 0 is half done too: b is counted over seed 0 (marked †, listed under the
    tables); c has no complete seed, so c alone leaves the averages. The matched line pairs
    DVK-MLP's and Scratch-MLP's rollouts over the counted seeds only."""
    header = dict(benchmark="inter", method="dvk-mlp", preset="cpu", rollouts=2, horizon=200, seeds=[0, 1])
    plan = {k: dict(name=k.upper(), folder=k, group="inter", role="train" if k == "a" else "test") for k in "abc"}
    yaws = C.even_yaws(2)
    wins = {"dvk-mlp": {("a", 0): [1, 1], ("a", 1): [1, 0], ("b", 0): [1, 0], ("b", 1): [1, 1], ("c", 0): [0, 1], ("c", 1): [0, 0]},
            "scratch-mlp": {("a", 0): [0, 1], ("a", 1): [0, 0], ("b", 0): [0, 0], ("b", 1): [1], ("c", 0): [1]}}
    got = {}
    for method, w in wins.items():
        json_path = tmp_path / f"inter_{method}.json"
        part = C.ShardPart(json_path, (1, 1), dict(header, method=method), fresh=True)
        for (key, seed), xs in w.items():
            part.add(key, plan[key], seed, [dict(yaw_deg=y, success=bool(x), steps=9) for y, x in zip(yaws, xs)])
        got[method] = C.merge_results(json_path, dict(header, method=method), plan)
        del part
    dvk, scratch = (got[m]["objects"] for m in wins)
    assert not any("incomplete" in e for e in dvk.values())
    assert scratch["b"]["incomplete"] == "3 of 4 rollouts" and scratch["b"]["complete_seeds"] == [0]
    assert C.counted(scratch["b"]) and (C.rate_of(scratch["b"]).k, C.rate_of(scratch["b"]).n) == (0, 2)
    assert scratch["c"]["complete_seeds"] == [] and not C.counted(scratch["c"])
    avg = C.role_averages(got["scratch-mlp"])["test"]
    assert (avg.k, avg.n) == (0, 2)                                  # b over seed 0; c not counted
    a, b = C.matched_rates(got["scratch-mlp"], got["dvk-mlp"], "test")
    assert (a.k, a.n, b.k, b.n) == (0, 2, 1, 2)                      # b's seed-0 yaws only
    C.write_table(tmp_path / "t.md", got["scratch-mlp"], {})
    table = (tmp_path / "t.md").read_text()
    assert "| Test | B | 0.0 (0/2, 0-66) † |" in table
    assert "seeds complete for it: B (seeds 0 of 0, 1; 3 of 4 rollouts)." in table
    assert "Incomplete (no seed complete yet, not in the averages): C (1 of 4 rollouts)." in table
    assert "| Out-Of-Distribution Avg. | (1 object) | 0.0 (0/2, 0-66) |" in table
    C.write_comparison(tmp_path, "inter", {})
    comparison = (tmp_path / "inter_comparison.md").read_text()
    assert "0.0 (0/2, 0-66) †" in comparison and "Scratch-MLP: † Rollouts still to run" in comparison
    assert "out-of-distribution 0/2 against 1/2" in comparison


def test_the_comparison_says_which_dtype_each_seeds_policy_computed_in(tmp_path):
    """Seeds rolled out on machines of different kinds: seed 0's policy record says bf16, seed 1's
    fp32, seed 2 has rollouts but no record (rolled out before 05 kept them): the line under the
    comparison table names each, and results without any record say nothing of dtypes."""
    header = dict(benchmark="inter", method="scratch-mlp", preset="cpu", rollouts=1, horizon=200, seeds=[0, 1, 2])
    plan = {"a": dict(name="A", folder="a", group="inter", role="test")}
    json_path = tmp_path / "inter_scratch-mlp.json"
    part = C.ShardPart(json_path, (1, 1), header, fresh=True)
    for seed, dtype in ((0, "bf16"), (1, "fp32"), (2, None)):
        part.add("a", plan["a"], seed, [dict(yaw_deg=0.0, success=seed == 1, steps=9)],
                 policy=dict(digest=str(seed), epoch=40, matmul_dtype=dtype) if dtype else None)
    del part
    results = C.merge_results(json_path, header, plan)
    assert C.dtypes_note(results) == "; policies' matmul dtype: bf16 (seed 0), fp32 (seed 1), not recorded (seed 2)"
    C.write_comparison(tmp_path, "inter", {})
    assert "horizon 200; policies' matmul dtype: bf16 (seed 0), fp32 (seed 1), not recorded (seed 2)" in \
        (tmp_path / "inter_comparison.md").read_text()
    for e in results["objects"].values():
        e.pop("policies")
    assert C.dtypes_note(results) == ""


def test_merged_dtype_fields_do_not_depend_on_which_part_was_written_last(tmp_path):
    """Two parts, seed 0 rolled out in bf16 and seed 1 in fp32: the merged JSON's top-level dtype
    says 'mixed' whichever part is newer (a clean clone gives the parts arbitrary mtimes); with
    seed 1 in bf16 too it says bf16. Its files get the umask's mode, not mkstemp's 0600."""
    plan = {"a": dict(name="A", folder="a", group="inter", role="test")}
    for dtype1, want in (("fp32", "mixed"), ("bf16", "bf16")):
        out = tmp_path / dtype1
        json_path = out / "inter_scratch-mlp.json"
        for i, (seed, dtype) in enumerate(((0, "bf16"), (1, dtype1))):
            header = dict(benchmark="inter", method="scratch-mlp", preset="cpu", rollouts=1, horizon=200,
                          seeds=[seed], matmul_dtype=dtype)
            part = C.ShardPart(json_path, (i + 1, 2), header, fresh=True)
            part.add("a", plan["a"], seed, [dict(yaw_deg=0.0, success=True, steps=9)],
                     policy=dict(digest=str(seed), epoch=40, matmul_dtype=dtype))
            del part
        header = dict(benchmark="inter", method="scratch-mlp", preset="cpu", rollouts=1, horizon=200, seeds=[0, 1])
        parts = sorted(C.parts_dir(json_path).glob("shard*.json"))
        for newest in parts:                                  # each part the newest in turn
            os.utime(newest, (time.time() + 10, time.time() + 10))
            assert C.merge_results(json_path, header, plan)["matmul_dtype"] == want
            os.utime(newest, (time.time() - 10, time.time() - 10))
        mode = os.stat(json_path).st_mode & 0o777
        assert mode == 0o666 & ~C.UMASK and mode & 0o044 == 0o044 & ~C.UMASK


def test_same_seed_demos_are_byte_identical_sharded_and_resumed(chain, tmp_path):
    """01 again with the same seed, in two pieces: shard 2/2 (the screwdriver alone) stopped after
    one episode, then the whole preset, which finishes the screwdriver from its saved episode. Both
    files equal the uninterrupted session run byte for byte (np.savez would stamp the time), and so
    do the features 02 extracts from them."""
    want = chain["demos"]
    out = tmp_path / "demos"
    r = run("01_collect_demos.py", "--preset", "tiny", "--out", out, "--shard", "2/2", "--stop-after", 1)
    parts = C.episodes_dir(out, TINY_FOLDERS[1])
    assert "stopped by --stop-after" in r.stdout and not list(out.glob("*.npz"))
    assert [p.name for p in parts.iterdir()] == ["ep00000.npz"]
    r = run("01_collect_demos.py", "--preset", "tiny", "--out", out)
    assert not parts.exists()
    for folder in TINY_FOLDERS:
        a, b = C.load_demo(want / f"{folder}.npz", "01"), C.load_demo(out / f"{folder}.npz", "01")
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), folder
        assert (want / f"{folder}.npz").read_bytes() == (out / f"{folder}.npz").read_bytes(), folder
        with zipfile.ZipFile(out / f"{folder}.npz") as z:
            assert {i.date_time for i in z.infolist()} == {C.NPZ_DATE}
    assert len(a["episode_starts"]) == 3 and len(a["images"]) > 100          # 2 episodes of the screwdriver
    # and what follows from them: the screwdriver's features, extracted as shard 2/2, equal the session's
    feats = tmp_path / "features"
    run("02_extract_features.py", "--preset", "tiny", "--demos", out, "--out", feats, "--shard", "2/2")
    assert [p.name for p in feats.glob("*.npz")] == [f"{TINY_FOLDERS[1]}.npz"]
    assert (feats / f"{TINY_FOLDERS[1]}.npz").read_bytes() == (chain["features"] / f"{TINY_FOLDERS[1]}.npz").read_bytes()


def test_interrupted_training_resumes_to_the_same_weights(chain, tmp_path):
    """04 stopped after 7 of its 20 epochs, then run again: it resumes from resume.pt (weights,
    Adam, RNGs) and ends with the uninterrupted session run's weights and losses, exactly."""
    args = ["--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
            "--references", chain["features"] / "references.npz", "--runs", tmp_path]
    r = run("04_train_bc.py", *args, "--stop-after", 7)
    run_dir = tmp_path / "inter_dvk-mlp_s0"
    assert "stopped after epoch 7 of 20" in r.stdout and (run_dir / C.RESUME_FILE).exists()
    assert len((run_dir / "train_log.jsonl").read_text().splitlines()) == 7 and not (run_dir / "policy.pt").exists()
    r = run("04_train_bc.py", *args)
    assert "resuming after epoch 7" in r.stdout
    want, got = (torch.load(d / "policy.pt", weights_only=False) for d in (chain["runs"] / "inter_dvk-mlp_s0", run_dir))
    assert want["state_dict"].keys() == got["state_dict"].keys()
    assert all(torch.equal(want["state_dict"][k], got["state_dict"][k]) for k in want["state_dict"])
    losses = [[json.loads(l)["loss"] for l in (d / "train_log.jsonl").read_text().splitlines()]
              for d in (chain["runs"] / "inter_dvk-mlp_s0", run_dir)]
    assert losses[0] == losses[1] and len(losses[0]) == 20 and losses[0][0] > losses[0][-1]
    assert got["epoch"] == 20 and got["matmul_dtype"] == C.MATMUL_DTYPE_DEFAULT == want["matmul_dtype"]   # the dtype is recorded
    assert str(np.load(chain["features"] / "references.npz")["matmul_dtype"]) == C.MATMUL_DTYPE_DEFAULT     # 03's K-Means too


def test_a_seed_is_never_resumed_with_another_policy(chain, tmp_path):
    """05 records each seed's policy (weights digest, kept epoch, dtypes) beside its rollouts; a
    rerun whose --runs holds other weights for that seed (retrained, or trained on another kind of
    CPU) fails in one line before any rollout, instead of mixing two policies in one seed; so does
    one whose rollouts carry no record (05 cannot tell which policy made them). --force takes the
    seed's rollouts by other policies out first: stopped after one rollout, the seed holds that one
    only, and a rerun without --force finishes it with the new policy."""
    res, runs = tmp_path / "results", tmp_path / "runs"
    res.mkdir()
    shutil.copy(chain["results"] / "expert_ceiling.json", res)
    shutil.copytree(chain["runs"] / "inter_dvk-mlp_s0", runs / "inter_dvk-mlp_s0")
    policy = runs / "inter_dvk-mlp_s0" / "policy.pt"
    args = ["--preset", "tiny", "--runs", runs, "--results", res, "--envs", 1]
    run("05_evaluate.py", *args, "--stop-after", 1)
    model, meta = C.load_policy(policy, "04")
    want = C.policy_record(model, meta)
    got = json.loads((res / "inter_dvk-mlp.json").read_text())["objects"][f"inter/{TINY_FOLDERS[0]}"]["policies"]
    assert got == {"0": want} and want["epoch"] == meta["epoch"] and want["matmul_dtype"] == meta["matmul_dtype"]
    blob = torch.load(policy, weights_only=False)                  # the same seed, other weights
    name = next(iter(blob["state_dict"]))
    blob["state_dict"][name] = blob["state_dict"][name] + 1e-3
    torch.save(blob, policy)
    other = C.policy_record(*C.load_policy(policy, "04"))["digest"]
    assert other != want["digest"]
    before = (res / "inter_dvk-mlp.json").read_text()
    line = one_line_error(run("05_evaluate.py", *args, ok=False), "seed 0's rollouts", want["digest"], other, "--force")
    assert "--results" in line and (res / "inter_dvk-mlp.json").read_text() == before     # nothing run or written
    for f in [res / "inter_dvk-mlp.json", *C.part_files(res / "inter_dvk-mlp.json")]:   # rollouts with no record
        d = json.loads(f.read_text())
        for e in d["objects"].values():
            e.pop("policies", None)
        f.write_text(json.dumps(d))
    line = one_line_error(run("05_evaluate.py", *args, ok=False), "a policy it did not record", other)
    # --force stopped after one rollout: the unrecorded rollouts of seed 0 are out, not mixed with the new
    run("05_evaluate.py", *args, "--force", "--stop-after", 1)
    objects = {k: e for k, e in json.loads((res / "inter_dvk-mlp.json").read_text())["objects"].items()
               if "missing" not in e}
    assert sum(len(e["seeds"].get("0", [])) for e in objects.values()) == 1
    assert [e["policies"]["0"]["digest"] for e in objects.values() if e["seeds"].get("0")] == [other]
    assert all("incomplete" in e for e in objects.values())
    run("05_evaluate.py", *args)                                   # resumes with the same policy, no --force
    objects = {k: e for k, e in json.loads((res / "inter_dvk-mlp.json").read_text())["objects"].items()
               if "missing" not in e}
    assert not any("incomplete" in e for e in objects.values())
    assert all(e["policies"] == {"0": dict(want, digest=other)} for e in objects.values())


def test_05_shards_merged_equal_the_unsharded_run(chain, tmp_path):
    """The tiny benchmark's evaluation in two shards (each object's yaws 0 and 180 fall in
    different shards), the first interrupted after one rollout: while a part is missing the table
    lists the objects as incomplete; merged, every rollout and the table equal the session's
    unsharded run, and the rerun skips the finished rollout."""
    res = tmp_path / "results"
    res.mkdir()
    shutil.copy(chain["results"] / "expert_ceiling.json", res)
    args = ["--preset", "tiny", "--runs", chain["runs"], "--results", res]
    r = run("05_evaluate.py", *args, "--shard", "1/2", "--envs", 1, "--stop-after", 1)
    table = (res / "inter_dvk-mlp.md").read_text()
    assert "stopped by --stop-after" in r.stdout
    assert "Incomplete (no seed complete yet, not in the averages): Mug D (1 of 2 rollouts), " \
           "Screwdriver (0 of 2 rollouts), Mug A (0 of 2 rollouts)." in table
    r = run("05_evaluate.py", *args, "--shard", "1/2")
    assert r.stdout.count("already evaluated, skipping") == 1                  # Mug D's yaw 0, run before
    run("05_evaluate.py", *args, "--shard", "2/2")
    parts = sorted(p.name for p in C.parts_dir(res / "inter_dvk-mlp.json").glob("*.json"))
    assert parts == ["shard1of2.json", "shard2of2.json"]
    want = json.loads((chain["results"] / "inter_dvk-mlp.json").read_text())
    got = json.loads((res / "inter_dvk-mlp.json").read_text())
    assert got["objects"].keys() == want["objects"].keys() and sum("seeds" in e for e in got["objects"].values()) == 3
    for key, e in want["objects"].items():
        assert got["objects"][key].get("seeds") == e.get("seeds"), key
        assert "incomplete" not in got["objects"][key] and got["objects"][key].get("missing") == e.get("missing")
    assert (res / "inter_dvk-mlp.md").read_text() == (chain["results"] / "inter_dvk-mlp.md").read_text()
    assert got["matmul_dtype"] == C.MATMUL_DTYPE_DEFAULT == got["vit_dtype"]
    (res / "inter_dvk-mlp.json").unlink()                 # --merge alone rebuilds the results from the parts
    (res / "inter_dvk-mlp.md").unlink()
    run("05_evaluate.py", *args, "--merge")
    assert json.loads((res / "inter_dvk-mlp.json").read_text())["objects"] == got["objects"]
    assert (res / "inter_dvk-mlp.md").read_text() == (chain["results"] / "inter_dvk-mlp.md").read_text()


def test_05_ensemble_of_a_seed_with_itself_rolls_out_as_the_seed(chain, tmp_path):
    """05 --ensemble 0 0: the tiny DVK policy averaged with itself is that policy, so every rollout
    equals the session's seed-0 run; the JSON and the table say it was one policy of seeds [0, 0],
    --merge keeps that, and a contradicting --ensemble is a one-line error."""
    res = tmp_path / "results"
    res.mkdir()
    shutil.copy(chain["results"] / "expert_ceiling.json", res)
    args = ["--preset", "tiny", "--runs", chain["runs"], "--results", res]
    run("05_evaluate.py", *args, "--ensemble", 0, 0)
    want = json.loads((chain["results"] / "inter_dvk-mlp.json").read_text())
    got = json.loads((res / "inter_dvk-mlp.json").read_text())
    assert got["ensemble"] == [0, 0] and got["seeds"] == [0] and "ensemble" not in want
    for key, e in want["objects"].items():
        assert got["objects"][key].get("seeds") == e.get("seeds"), key
        if "policies" in e:
            rec = got["objects"][key]["policies"]["0"]
            assert rec["members"] == [e["policies"]["0"]["digest"]] * 2 and rec["digest"] != rec["members"][0]
    assert "ONE policy averaging seeds [0, 0]" in (res / "inter_dvk-mlp.md").read_text()
    run("05_evaluate.py", "--preset", "tiny", "--results", res, "--merge")
    assert json.loads((res / "inter_dvk-mlp.json").read_text())["ensemble"] == [0, 0]
    r = run("05_evaluate.py", "--preset", "tiny", "--results", res, "--merge", "--ensemble", 0, 1, ok=False)
    one_line_error(r, "holds --ensemble [0, 0], not [0, 1]")


def test_merge_keeps_the_settings_the_results_were_run_with(tmp_path):
    """05 --merge with no flags merges under the JSON's R, R_train, horizon and seeds, not the
    preset's (under those it would find none of the rollouts and rewrite the table empty); without the
    JSON it takes them from the newest part; a flag that contradicts them is a one-line error."""
    res = tmp_path / "results"
    json_path = res / "inter_dvk-mlp.json"
    header = dict(benchmark="inter", method="dvk-mlp", preset="tiny", rollouts=4, horizon=30, seeds=[0, 1],
                  train_rollouts=2)
    plan = {"inter/a": dict(name="A", folder="a", group="inter", role="test"),
            "inter/b": dict(name="B", folder="b", group="inter", role="train")}
    part = C.ShardPart(json_path, (1, 1), header, fresh=True)
    yaws = C.even_yaws(4)
    for s in (0, 1):
        part.add("inter/a", plan["inter/a"], s, [dict(yaw_deg=y, success=j < 3 - s, steps=20) for j, y in enumerate(yaws)])
        part.add("inter/b", plan["inter/b"], s, [dict(yaw_deg=yaws[j], success=True, steps=25) for j in (0, 2)])
    want = C.merge_results(json_path, header, plan)
    assert C.rate_of(want["objects"]["inter/a"]).k == 5 and "incomplete" not in want["objects"]["inter/a"]
    for drop_json in (False, True):
        if drop_json:
            json_path.unlink()
        run("05_evaluate.py", "--preset", "tiny", "--merge", "--results", res)    # the preset says R=2, seeds [0]
        assert json.loads(json_path.read_text()) == want
        assert "5/8" in (res / "inter_dvk-mlp.md").read_text()
    r = run("05_evaluate.py", "--preset", "tiny", "--merge", "--results", res, "--rollouts", 6, ok=False)
    one_line_error(r, "holds --rollouts 4, not 6")
    assert json.loads(json_path.read_text()) == want                               # nothing rewritten


def test_expert_shards_equal_the_unsharded_rollouts(tmp_path):
    """The scripted expert through the harness on Mug D, 3 yaws, unsharded and in shards 1/2 + 2/2
    merged: the same success and the same step of the lift at every yaw (the steps differ between
    yaws, so a mixed-up merge would show)."""
    a, b = tmp_path / "a", tmp_path / "b"
    args = ["--expert", "--objects", "Mug D", "--rollouts", 3, "--horizon", 200]
    run("05_evaluate.py", *args, "--results", a)
    run("05_evaluate.py", *args, "--results", b, "--shard", "1/2")
    run("05_evaluate.py", *args, "--results", b, "--shard", "2/2")
    key = "expert/" + C.folder_name("Mug D")
    want, got = (json.loads((d / "expert.json").read_text())["objects"][key]["seeds"]["0"] for d in (a, b))
    assert [r["yaw_deg"] for r in got] == [0.0, 120.0, 240.0] and got == want
    assert sum(r["success"] for r in want) >= 2 and len({r["steps"] for r in want}) > 1, want


def test_04_shards_split_folds_seeds_and_methods(chain, tmp_path):
    """04 with 3 seeds x 2 methods = 6 runs in the order seed-major; shard 2/4 trains positions 1
    and 5: [CLS]-MLP seeds 0 and 2 (1 epoch each, no rollout check)."""
    run("04_train_bc.py", "--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
        "--references", chain["features"] / "references.npz", "--runs", tmp_path, "--seeds", 0, 1, 2,
        "--methods", "dvk-mlp", "cls-mlp", "--shard", "2/4", "--epochs", 1, "--eval-rollouts", 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inter_cls-mlp_s0", "inter_cls-mlp_s2"]
    metas = [torch.load(tmp_path / n / "policy.pt", weights_only=False) for n in ("inter_cls-mlp_s0", "inter_cls-mlp_s2")]
    assert [(m["method"], m["seed"], m["epoch"]) for m in metas] == [("cls-mlp", 0, 1), ("cls-mlp", 2, 1)]
