"""Stages 02-03 end to end on the tiny demos (the session's `chain`: 01 tiny -> 02 at 112 px -> 03):
well-formed features and references, the two figures, skipping, and one clear line (exit 2)
for each bad input a user can cause."""
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import common as C
from conftest import run_script, user_error

TINY = C.PRESETS["tiny"]["objects"]                       # Mug D, Screwdriver
SCREWDRIVER = C.folder_name("Screwdriver")


@pytest.fixture(scope="module")
def short_demos(tiny_demos, tmp_path_factory):
    """The Screwdriver's first 16 frames as a one-episode demo file: fast input for error cases."""
    demos, _ = tiny_demos
    d = C.load_npz(demos / f"{SCREWDRIVER}.npz", "01")
    for k in ("images", "proprio", "actions"):
        d[k] = d[k][:16]
    d["episode_starts"] = np.array([0, 16])
    out = tmp_path_factory.mktemp("short_demos")
    np.savez(out / f"{SCREWDRIVER}.npz", **d)
    return out


def test_features_are_well_formed(chain):
    demos, feats, r02 = chain["demos"], chain["features"], chain["r02"]
    for name in TINY:
        folder = C.folder_name(name)
        demo = C.load_npz(demos / f"{folder}.npz", "01")
        f = C.load_npz(feats / f"{folder}.npz", "02")
        T = len(demo["images"])
        assert f["keys"].shape == (T, 8, 8, 384) and f["keys"].dtype == np.float16   # 112 px / 14
        assert f["saliency"].shape == (T, 8, 8) and f["saliency"].dtype == np.float16
        assert np.isfinite(f["keys"]).all() and np.abs(f["keys"]).max() > 0.5
        sal = f["saliency"].reshape(T, -1).astype(np.float32)
        assert np.allclose(sal.min(1), 0, atol=1e-3) and np.allclose(sal.max(1), 1, atol=1e-3)  # min-max
        assert str(f["backbone"]) == "dinov2_vits14_imgfocus" and int(f["grid"]) == 8
        assert int(f["image_size"]) == 112 and int(f["demo_image_size"]) == 96
        assert int(f["frames"]) == T and np.array_equal(f["episode_starts"], demo["episode_starts"])
        assert str(f["object"]) == folder and str(f["dtype"]) == C.MATMUL_DTYPE_DEFAULT
        # consecutive frames of one episode look alike, frames of the two objects less so
        k = torch.nn.functional.normalize(torch.from_numpy(f["keys"][:2]).float().flatten(1, 2), dim=-1)
        assert float((k[0] * k[1]).sum(-1).mean()) > 0.95
    assert re.search(r"\d+ frames in [\d.]+ s: [\d.]+ frames/s \(dinov2_vits14_imgfocus, " + C.MATMUL_DTYPE_DEFAULT + r", batch 16, 112 px", r02.stdout)
    assert not list(feats.glob("*.tmp*")) and not list(feats.glob(".*tmp*"))


def test_existing_features_are_skipped_unless_forced(chain):
    demos, feats = chain["demos"], chain["features"]
    path = feats / f"{SCREWDRIVER}.npz"
    before = path.stat().st_mtime_ns
    r = run_script("02_extract_features.py", "--preset", "tiny", "--demos", demos, "--out", feats)
    assert r.stdout.count("exists, skipping") == 2 and "--force" in r.stdout
    assert path.stat().st_mtime_ns == before


def first_episode_demo(demo: dict, out: Path, flip=False) -> Path:
    """The demo's first episode alone as a demo file in `out` (flip: its images mirrored)."""
    T, E, s1 = len(demo["images"]), len(demo["episode_starts"]) - 1, int(demo["episode_starts"][1])
    d = {k: (v[:s1] if v.ndim and len(v) == T else v[:1] if v.ndim and len(v) == E else v) for k, v in demo.items()}
    d["episode_starts"] = np.array([0, s1])
    if flip:
        d["images"] = np.ascontiguousarray(d["images"][:, :, ::-1])
    out.mkdir()
    np.savez(out / f"{SCREWDRIVER}.npz", **d)
    return out


def test_reuse_copies_the_matching_episodes_and_computes_the_rest(tiny_demos, tmp_path):
    """02 --reuse (a 120-demo run extends a 60-demo one by seed): the leading episodes a previous
    features file holds with the same frames are copied, by digest or, for a file without digests,
    checked by the ViT on their first and last frames; the rest is computed as without --reuse;
    a previous file of other frames reuses nothing."""
    demos, _ = tiny_demos
    demo = C.load_npz(demos / f"{SCREWDRIVER}.npz", "01")
    s1, E = int(demo["episode_starts"][1]), len(demo["episode_starts"]) - 1            # 65 frames, 2 episodes
    args = ("--objects", "Screwdriver", "--image-size", 56, "--threads", 1)
    run_script("02_extract_features.py", *args, "--demos", demos, "--out", tmp_path / "fresh")
    fresh = C.load_npz(tmp_path / "fresh" / f"{SCREWDRIVER}.npz", "02")
    for name, flip in (("prev", False), ("mirrored", True)):
        run_script("02_extract_features.py", *args, "--demos", first_episode_demo(demo, tmp_path / f"{name}_demos", flip),
                   "--out", tmp_path / name)
        prev = C.load_npz(tmp_path / name / f"{SCREWDRIVER}.npz", "02")
        assert np.array_equal(prev["image_hash"], fresh["image_hash"][:s1]) != flip
        (tmp_path / f"{name}_nohash").mkdir()                   # as files written before image_hash existed
        np.savez(tmp_path / f"{name}_nohash" / f"{SCREWDRIVER}.npz", **{k: v for k, v in prev.items() if k != "image_hash"})
    for name in ("prev", "prev_nohash", "mirrored", "mirrored_nohash"):
        r = run_script("02_extract_features.py", *args, "--demos", demos, "--out", tmp_path / f"from_{name}",
                       "--reuse", tmp_path / name)
        got = C.load_npz(tmp_path / f"from_{name}" / f"{SCREWDRIVER}.npz", "02")
        assert np.array_equal(got["image_hash"], fresh["image_hash"]) and int(got["frames"]) == len(demo["images"])
        for k in ("keys", "saliency", "cls", "gem"):
            assert got[k].shape == fresh[k].shape
        a, b = (torch.from_numpy(x["keys"]).float() for x in (got, fresh))                # T x 4 x 4 x 384
        assert float(torch.nn.functional.cosine_similarity(a, b, dim=-1).min()) > 0.999
        if name.startswith("prev"):
            assert f"1 of {E} episodes ({s1} frames) reused" in r.stdout
            assert f"{len(demo['images']) - s1} frames computed" in r.stdout
            prev = C.load_npz(tmp_path / name / f"{SCREWDRIVER}.npz", "02")
            assert np.array_equal(got["keys"][:s1], prev["keys"])                         # copied, not recomputed
        else:
            assert "no episode" in r.stdout and "all frames computed" in r.stdout
    line = user_error("02_extract_features.py", *args, "--demos", demos, "--out", tmp_path / "x",
                      "--reuse", tmp_path / "none")
    assert "--reuse" in line and "is not a folder" in line


def test_fp32_agrees_with_bf16(chain, short_demos, tmp_path):
    """The chain's features in the default dtype against the other one, on the same 16 frames (on
    an AVX2-only CPU the default is fp32 and this runs bf16, emulated: slow but correct)."""
    other = "fp32" if C.MATMUL_DTYPE_DEFAULT == "bf16" else "bf16"
    run_script("02_extract_features.py", "--preset", "tiny", "--objects", "Screwdriver", "--dtype", other,
               "--demos", short_demos, "--out", tmp_path)
    got = C.load_npz(tmp_path / f"{SCREWDRIVER}.npz", "02")
    assert str(got["dtype"]) == other
    a = torch.from_numpy(got["keys"]).float()                                                  # 16 x 8 x 8 x 384
    b = torch.from_numpy(C.load_npz(chain["features"] / f"{SCREWDRIVER}.npz", "02")["keys"][:16]).float()
    assert float(torch.nn.functional.cosine_similarity(a, b, dim=-1).min()) > 0.999


def test_references_are_well_formed(chain):
    feats, r03 = chain["features"], chain["r03"]
    ref = C.load_npz(feats / "references.npz", "03")
    M, m = C.M_CANDIDATES, C.M_KEEP
    F_ = ref["reference_features"]
    assert F_.shape == (m, 384) and F_.dtype == np.float32
    assert np.allclose(np.linalg.norm(F_, axis=1), 1, atol=1e-4)
    assert np.array_equal(F_, ref["centroids"][ref["kept"]])
    votes, kept = ref["votes"], ref["kept"]
    assert votes.shape == (M,) and len(set(kept.tolist())) == m
    assert np.all(np.diff(votes[kept]) <= 0)                               # ranked by votes
    assert votes[kept].min() >= np.delete(votes, kept).max()               # the top m
    frames = [int(C.load_npz(feats / f"{C.folder_name(n)}.npz", "02")["frames"]) for n in TINY]
    J = sum(frames)                                                        # tiny: every frame
    assert int(ref["frames"]) == J and votes.max() <= J and votes[kept[0]] > J // 4
    assert ref["cluster_sizes"].sum() == J * 64 and ref["cluster_sizes"].min() > 0
    assert (int(ref["M"]), int(ref["m"]), float(ref["tau"])) == (M, m, C.TAU)
    assert str(ref["backbone"]) == "dinov2_vits14_imgfocus" and int(ref["grid"]) == 8 and int(ref["image_size"]) == 112
    assert list(ref["objects"]) == [C.folder_name(n) for n in TINY] and int(ref["every"]) == 1
    assert 0 < float(ref["inertia"]) < J * 64 and float(ref["kmeans_seconds"]) > 0
    # every reference is close to some patch of the training frames (it is a centroid of them)
    keys = torch.from_numpy(C.load_npz(feats / f"{SCREWDRIVER}.npz", "02")["keys"]).float().flatten(0, 2)
    best = (torch.nn.functional.normalize(keys, dim=1) @ torch.from_numpy(F_).T).max(0).values  # m
    assert float(best.median()) > 0.9
    assert "K-Means:" in r03.stdout and "kept m=50 of M=100" in r03.stdout


def test_figures_are_drawn(chain):
    feats = chain["features"]
    for name in ("keypoints.png", "similarity.png"):
        img = np.asarray(Image.open(feats / "figures" / name).convert("RGB"))
        assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 20
    kp = np.asarray(Image.open(feats / "figures" / "keypoints.png").convert("RGB"))
    assert kp.shape[1] > 2.5 * kp.shape[0] / 2                             # 2 objects x 4 frames


def test_census_tallies_every_keypoint_of_the_expert_episodes(chain, tmp_path):
    """03 --census (issue 11): each of the m keypoints of every 5th frame of the expert's episodes
    is counted on one segmentation class; the report's shares sum to one and some land on the object."""
    feats = chain["features"]
    run_script("03_cluster_references.py", "--preset", "tiny", "--census", "--features", feats, "--demos",
               chain["demos"], "--out", feats / "references.npz", "--census-rollouts", 1, "--results", tmp_path)
    report = C.load_json(tmp_path / "keypoint_census.json", "03 --census")
    m = len(np.load(feats / "references.npz")["reference_features"])
    counts = np.array(report["sets"]["expert, training objects"]["counts"])   # m x 5
    assert counts.shape == (m, len(C.SEG_CLASSES)) and counts.sum() > 0
    assert len(set(counts.sum(1))) == 1                                      # every reference counted on every frame
    share = report["sets"]["expert, training objects"]["share"]
    assert abs(sum(share.values()) - 1) < 1e-9 and share["object"] > 0
    assert "| expert, training objects |" in (tmp_path / "keypoint_census.md").read_text()
    assert np.asarray(Image.open(tmp_path / "keypoint_census.png").convert("RGB")).std() > 20


def test_object_oracle_keeps_the_candidates_that_land_on_the_object(chain, tmp_path):
    """03 --census --oracle-references (issue 11's diagnosis): all M candidates are tallied and the m
    whose keypoints land on the object most often are kept, most first; planted counts, then the
    tiny chain's file (its rows are --out's centroids, the shares by cluster id)."""
    counts = np.array([[1, 0, 9, 0, 0], [8, 2, 0, 0, 0], [0, 0, 0, 0, 0], [5, 0, 0, 5, 0], [10, 0, 0, 0, 0]])
    rank, share = C.object_oracle(counts, 3)
    assert rank.tolist() == [4, 1, 3] and np.allclose(share, [0.1, 0.8, 0.0, 0.5, 1.0])   # the empty row: 0, not NaN
    feats, out = chain["features"], tmp_path / "references_oracle.npz"
    run_script("03_cluster_references.py", "--preset", "tiny", "--census", "--features", feats, "--demos", chain["demos"],
               "--out", feats / "references.npz", "--census-rollouts", 1, "--m", 5, "--oracle-references", out,
               "--results", tmp_path)
    base, oracle = np.load(feats / "references.npz"), np.load(out)
    M = len(base["centroids"])
    assert str(oracle["selection"]) == "object-oracle" and int(oracle["m"]) == 5 and oracle["object_share"].shape == (M,)
    assert np.array_equal(oracle["reference_features"], base["centroids"][oracle["kept"]])
    shares = oracle["object_share"][oracle["kept"]]
    assert (np.diff(shares) <= 0).all() and shares[-1] >= np.sort(oracle["object_share"])[-5] and shares[0] > 0
    counts = np.array(C.load_json(tmp_path / "keypoint_census.json", "03")["sets"]["expert, training objects"]["counts"])
    assert counts.shape == (M, len(C.SEG_CLASSES))                       # every candidate tallied, in vote order
    assert np.allclose(np.sort(counts[:, 0] / counts.sum(1)), np.sort(oracle["object_share"]))
    line = user_error("03_cluster_references.py", "--preset", "tiny", "--census", "--features", feats, "--demos",
                      chain["demos"], "--out", feats / "references.npz", "--oracle-references", out,
                      "--census-policy", tmp_path / "policy.pt")
    assert "--oracle-references tallies the expert only" in line

# --- bad input: one line, exit 2 -------------------------------------------------------------

def test_02_demos_missing(tmp_path):
    line = user_error("02_extract_features.py", "--preset", "tiny", "--demos", tmp_path / "none",
                      "--out", tmp_path / "f")
    assert "not found" in line and "run `python 01_collect_demos.py --preset tiny" in line   # the user's preset


def test_02_bad_image_shape(short_demos, tmp_path):
    d = C.load_npz(short_demos / f"{SCREWDRIVER}.npz", "01")
    d["images"] = d["images"][..., 0]                                      # T x H x W: grey, no channels
    np.savez(tmp_path / f"{SCREWDRIVER}.npz", **d)
    line = user_error("02_extract_features.py", "--objects", "Screwdriver", "--demos", tmp_path,
                      "--out", tmp_path / "f", "--image-size", 56)
    assert "'images' should be uint8 T x H x W x 3" in line and "(16, 96, 96)" in line


def test_02_nan_features(short_demos, tmp_path):
    sd = C.ViT(patch_size=8, pos_grid=28, layerscale=False).init_random().state_dict()  # official DINO layout
    sd["blocks.5.norm1.weight"][:] = float("nan")
    torch.save(sd, tmp_path / "dino_nan.pth")
    line = user_error("02_extract_features.py", "--objects", "Screwdriver", "--demos", short_demos,
                      "--out", tmp_path / "f", "--backbone", "dino_vits8",
                      "--weights", tmp_path / "dino_nan.pth", "--image-size", 56)
    assert "NaN" in line and "nothing was written" in line
    assert not (tmp_path / "f" / f"{SCREWDRIVER}.npz").exists()


def test_03_features_missing(tiny_demos, tmp_path):
    demos, _ = tiny_demos
    line = user_error("03_cluster_references.py", "--preset", "tiny", "--demos", demos,
                      "--features", tmp_path, "--out", tmp_path / "r.npz")
    assert "not found" in line and "run `python 02_extract_features.py --preset tiny" in line


def test_03_mixed_grids(chain, short_demos, tmp_path):
    demos, feats = chain["demos"], chain["features"]
    shutil.copy(feats / f"{C.folder_name('Mug D')}.npz", tmp_path)           # 8 x 8 grid (112 px)
    run_script("02_extract_features.py", "--objects", "Screwdriver", "--demos", short_demos,
               "--out", tmp_path, "--image-size", 56)                       # 4 x 4 grid
    line = user_error("03_cluster_references.py", "--preset", "tiny", "--demos", demos,
                      "--features", tmp_path, "--out", tmp_path / "r.npz")
    assert "4 x 4 grid, 56 px" in line and "8 x 8 grid, 112 px" in line and "same --backbone" in line
    assert not (tmp_path / "r.npz").exists()


def edited_features(feats, tmp_path, edit):
    f = C.load_npz(feats / f"{SCREWDRIVER}.npz", "02")
    edit(f)
    np.savez(tmp_path / f"{SCREWDRIVER}.npz", **f)


def test_03_nan_features(chain, tmp_path):
    demos, feats = chain["demos"], chain["features"]
    edited_features(feats, tmp_path, lambda f: f["keys"].__setitem__((3, 2, 1), np.nan))
    line = user_error("03_cluster_references.py", "--objects", "Screwdriver", "--demos", demos,
                      "--features", tmp_path, "--out", tmp_path / "r.npz")
    assert "NaN" in line and SCREWDRIVER in line


def test_03_empty_cluster(chain, tmp_path):
    demos, feats = chain["demos"], chain["features"]
    # every patch of every frame the same descriptor: K-Means can fill only one of M=5 clusters
    edited_features(feats, tmp_path, lambda f: f["keys"].__setitem__(slice(None), f["keys"][0, 0, 0]))
    line = user_error("03_cluster_references.py", "--objects", "Screwdriver", "--demos", demos,
                      "--features", tmp_path, "--out", tmp_path / "r.npz", "--M", 5, "--m", 2)
    assert "K-Means left 4 of M=5 clusters empty" in line and "lower --M" in line


def test_03_more_clusters_than_vectors(chain, tmp_path):
    demos, feats = chain["demos"], chain["features"]
    line = user_error("03_cluster_references.py", "--preset", "tiny", "--demos", demos,
                      "--features", feats, "--out", tmp_path / "r.npz", "--every", 1000, "--M", 200)
    assert "--M 200 clusters but the bag holds only 128 vectors (2 frames x 8 x 8 patches)" in line


def test_first_frames_bag_holds_each_episodes_first_frames(chain, tmp_path):
    """03 --first-frames N clusters the first N frames of every episode (the scene before the arm
    comes near the object) instead of every k-th frame: the bag's frame count, the field in
    references.npz, and which frames they are (planted: each frame's keys carry its index)."""
    import importlib.util
    from conftest import ROOT
    spec = importlib.util.spec_from_file_location("stage03", ROOT / "03_cluster_references.py")
    stage03 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage03)
    keys = np.broadcast_to(np.arange(12, dtype=np.float16)[:, None, None, None], (12, 2, 2, 4))   # T x N x N x D
    planted = dict(keys=keys, saliency=np.zeros((12, 2, 2), np.float16), episode_starts=np.array([0, 5, 7, 12]))
    x, sal = stage03.bag_of_features([planted], 2, first_frames=3)
    assert x.view(-1, 4, 4)[:, 0, 0].tolist() == [0, 1, 2, 5, 6, 7, 8, 9] and sal.shape == (8, 4)   # episode 2 has 2 frames
    x, _ = stage03.bag_of_features([planted], 5)
    assert x.view(-1, 4, 4)[:, 0, 0].tolist() == [0, 5, 10]
    out = tmp_path / "references_first3.npz"
    run_script("03_cluster_references.py", "--preset", "tiny", "--features", chain["features"], "--demos", chain["demos"],
               "--first-frames", 3, "--M", 8, "--m", 4, "--out", out)
    refs = np.load(out)
    episodes = sum(len(np.load(chain["features"] / f"{C.folder_name(n)}.npz")["episode_starts"]) - 1 for n in TINY)
    assert int(refs["first_frames"]) == 3 and int(refs["frames"]) == 3 * episodes and refs["reference_features"].shape == (4, 384)


def test_first_frames_features_feed_the_still_input(chain, tmp_path):
    """02 --first-frames 3 computes each episode's first 3 frames only (the still input's): the same keys
    as the chain's every-frame file at those frames; 03 --first-frames 3 clusters them, 04 --first-frame
    only --first-frame-jitter 3 trains on them (its rows are the every-frame file's keypoints of those
    frames) and runs its check closed loop; any use that would read a frame not computed is one line."""
    demos, f3 = chain["demos"], tmp_path / "f3"
    run_script("02_extract_features.py", "--preset", "tiny", "--demos", demos, "--out", f3, "--first-frames", 3)
    for name in TINY:
        folder = C.folder_name(name)
        part, full = (C.load_npz(d / f"{folder}.npz", "02") for d in (f3, chain["features"]))
        starts = full["episode_starts"]
        rows = np.concatenate([np.arange(s, s + 3) for s in starts[:-1]])            # every episode is longer
        assert int(part["first_frames"]) == 3 and int(part["frames"]) == int(full["frames"]) == starts[-1]
        assert np.array_equal(C.held_frames(part), rows) and len(part["keys"]) == len(rows) < len(full["keys"]) / 5
        a, b = (torch.from_numpy(k).float() for k in (part["keys"], full["keys"][rows]))
        assert float(torch.nn.functional.cosine_similarity(a, b, dim=-1).min()) > 0.999
    refs = f3 / "references.npz"
    run_script("03_cluster_references.py", "--preset", "tiny", "--features", f3, "--demos", demos, "--out", refs,
               "--first-frames", 3)
    assert int(C.load_npz(refs, "03")["frames"]) == sum(len(C.load_npz(f3 / f"{C.folder_name(n)}.npz", "02")["keys"])
                                                         for n in TINY)
    three = ["--preset", "tiny", "--features", f3, "--demos", demos, "--out", tmp_path / "r.npz"]
    assert "--first-frames" in user_error("03_cluster_references.py", *three)                # the bag: every k-th frame
    assert "not frame 3" in user_error("03_cluster_references.py", *three, "--first-frames", 4)
    common = ["--preset", "tiny", "--demos", demos, "--features", f3, "--references", refs, "--runs", tmp_path]
    run_script("04_train_bc.py", *common, "--first-frame", "only", "--first-frame-jitter", 3, "--name", "still")
    _, meta = C.load_policy(tmp_path / "still" / "policy.pt", "04")
    assert meta["spec"]["first_frame_jitter"] == 3 and meta["selection"]["lifts"]       # checked closed loop
    folder = C.folder_name("Mug D")
    part, full = (dict(np.load(d / f"{folder}.npz")) for d in (f3, chain["features"]))
    K = C.rows_to_frames(C.vit_state_offline("dvk", part, meta["references"].numpy()), part)       # T x 2m
    K_full = C.vit_state_offline("dvk", full, meta["references"].numpy())                          # T x 2m
    starts = full["episode_starts"]
    assert len(K) == starts[-1]
    held = C.held_frames(part)
    assert (K[held] == K_full[held]).float().mean() > 0.99                        # near-ties may flip, no more
    assert torch.equal(K[starts[1] + 10], K[starts[1] + 2])                         # later frames: never read
    for bad in (["--first-frame", "beside"], ["--first-frame", "only", "--first-frame-jitter", 4], []):
        line = user_error("04_train_bc.py", *common, *bad, "--name", "bad")
        assert "--first-frames" in line and "--first-frame only" in line
    assert not (tmp_path / "bad").exists()
