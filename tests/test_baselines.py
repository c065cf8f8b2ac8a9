"""Baselines and ablations (paper Sec. V-VI): encoder output sizes, the spatial softmax, the GMM
head, the RNN's per-env state, a tiny training run of every method, a closed-loop evaluation of the
image baselines, the comparison / ablation tables, and missing pretrained weights."""
import json

import numpy as np
import pytest
import torch

import common as C
from conftest import one_line_error, run_script as run

METHODS = [("dvk", "mlp"), ("cls", "mlp"), ("cls_gem", "mlp"), ("scratch", "mlp"), ("scratch", "rnn")]


@pytest.fixture(scope="module")
def trained(chain):
    """Every method trained at --preset tiny on the chain's demos (no rollout checks): {id: log}.
    The image encoders are given a features folder that does not exist (they need no stage 02/03),
    the [CLS] ones a references file that does not exist (they read stage 02's token alone)."""
    logs = {}
    for enc, head in METHODS:
        mid = C.method_id(enc, head)
        vit = enc in C.VIT_STATES
        if mid != "dvk-mlp":                         # the chain trained DVK-MLP (with its rollout check)
            features = chain["features"] if vit else chain["features"].parent / "no_features_here"
            run("04_train_bc.py", "--preset", "tiny", "--encoder", enc, "--head", head, "--demos", chain["demos"],
                "--features", features, "--references", features / "no_references_here.npz",
                "--runs", chain["runs"], "--eval-rollouts", 0,
                *(["--epochs", 8] if mid == "scratch-mlp" else []))   # 40 steps: 20 of a ResNet-18 are too noisy
        path = chain["runs"] / f"inter_{mid}_s0" / "train_log.jsonl"
        logs[mid] = [json.loads(line)["loss"] for line in path.read_text().splitlines()]
    return logs


def test_encoders_give_the_stated_sizes(chain):
    feats = dict(np.load(chain["features"] / "Room_Essentials_Mug_White_Yellow.npz"))
    refs = np.load(chain["features"] / "references.npz")["reference_features"]            # m x 384
    T = len(feats["keys"])
    assert C.vit_state_offline("dvk", feats, refs).shape == (T, 2 * len(refs))
    assert C.vit_state_offline("cls", feats, refs).shape == (T, 384)
    assert C.vit_state_offline("cls_gem", feats, refs).shape == (T, 768)
    images = torch.randint(0, 256, (3, 84, 84, 3), dtype=torch.uint8)
    enc = C.ImageEncoder("scratch")
    assert enc.trunk(torch.rand(3, 3, 76, 76)).shape == (3, 512, 3, 3)      # robomimic's 84 -> 76 crop
    assert enc.train()(images).shape == (3, 64) and enc.eval()(images).shape == (3, 64)
    sl = C.ImageEncoder("sl", load_weights=False).eval()                     # architecture of a policy.pt
    assert sl.trunk.out_channels == 2048 and sl(images[:1]).shape == (1, 64)
    mvp = C.ImageEncoder("mvp", load_weights=False).eval()
    assert mvp.resize == 224 and mvp(torch.zeros(1, 224, 224, 3, dtype=torch.uint8)).shape == (1, 768)


def test_live_vit_state_equals_the_saved_one(chain):
    """05's live [CLS]+GeM (one batched ViT call) = 04's, read from stage 02's file."""
    demo = np.load(chain["demos"] / "Room_Essentials_Mug_White_Yellow.npz")
    feats = dict(np.load(chain["features"] / "Room_Essentials_Mug_White_Yellow.npz"))
    refs = np.load(chain["features"] / "references.npz")
    live = C.ViTStateEncoder("cls_gem", str(refs["backbone"]), refs["reference_features"], int(refs["image_size"]))
    state, kp = live(demo["images"][:5])
    saved = C.vit_state_offline("cls_gem", feats, None)[:5]
    assert kp is None and state.shape == (5, 768)
    assert torch.nn.functional.cosine_similarity(state, saved).min() > 0.999


def test_spatial_softmax_finds_the_planted_peak():
    """Keypoint k reads channel k (1x1 conv = identity); a spike in channel 0 at row 2, col 4 of a
    3 x 5 map and in channel 1 at row 0, col 0 -> expected (x, y) = (1, 1) and (-1, -1)."""
    ss = C.SpatialSoftmax(2, num_kp=2)
    with torch.no_grad():
        ss.conv.weight.copy_(torch.eye(2).view(2, 2, 1, 1))
        ss.conv.bias.zero_()
    f = torch.zeros(1, 2, 3, 5)
    f[0, 0, 2, 4] = f[0, 1, 0, 0] = 50.0
    assert torch.allclose(ss(f), torch.tensor([[[1.0, 1.0], [-1.0, -1.0]]]), atol=1e-6)


def test_gmm_head_learns_two_modes_and_samples_in_range():
    """Demonstrations that go +0.5 or -0.5 from the same state (a bimodal expert): an MSE head would
    average them to 0; the GMM keeps both. Its log-likelihood is finite and its low-noise samples
    lie in [-1, 1], split between the two modes."""
    torch.manual_seed(0)
    head = C.RNNGMMHead(in_dim=3, out_dim=2, hidden=16, layers=2, modes=5)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    x = torch.ones(64, 4, 3)                                                   # B x L x in
    for _ in range(300):
        a = torch.where(torch.rand(64, 4, 1) < 0.5, 0.5, -0.5).expand(64, 4, 2)
        loss = head.loss(x, a)
        opt.zero_grad()
        loss.backward()
        opt.step()
    d, _ = head.distribution(x[:1])
    assert torch.isfinite(d.log_prob(torch.tensor([[[1.0, -1.0]] * 4]))).all()
    assert d.log_prob(torch.full((1, 4, 2), 0.5)).mean() > d.log_prob(torch.zeros(1, 4, 2)).mean() + 5
    samples = torch.cat([head.act(x[:, 0])[0] for _ in range(8)])                # 512 x 2
    assert samples.abs().max() <= 1
    near = (samples[:, 0] - 0.5).abs() < 0.1
    assert ((samples[:, 0] + 0.5).abs() < 0.1).logical_or(near).float().mean() > 0.95
    assert 0.3 < near.float().mean() < 0.7


def test_rnn_policy_restarts_its_state_every_sequence_and_per_env():
    """LivePolicy keeps one LSTM state per env slot and restarts it every seq_len steps (trained on
    windows of seq_len from a zero state): step seq_len + 1 acts as step 1 on the same inputs, and
    another slot's steps do not disturb it."""
    spec = dict(encoder="scratch", head="rnn", hidden=[], rnn_hidden=16, rnn_layers=2, gmm_modes=5, seq_len=3)
    policy = C.LivePolicy(C.BCPolicy(spec).eval())
    rng = np.random.default_rng(0)
    obs = [dict(dvk_cam_image=rng.integers(0, 256, (96, 96, 3), dtype=np.uint8), robot0_eef_pos=rng.normal(size=3),
                robot0_eef_quat=rng.normal(size=4), robot0_gripper_qpos=rng.normal(size=2)) for _ in range(4)]
    for slot in (0, 1):
        policy.reset(slot, None, 0.0)
    acts = []
    for t in range(4):
        torch.manual_seed(1)                           # the GMM draws its component: same draw each step
        acts.append(policy.act([obs[t % 3]], [0])[0][0])
        policy.act([obs[3]], [1])                      # slot 1 steps in between
    assert np.allclose(acts[3], acts[0]) and not np.allclose(acts[1], acts[0], atol=1e-5)


def test_tiny_training_of_every_method_lowers_its_loss(trained):
    """--preset tiny: MSE of the feature-state MLPs >= 10x down (measured 30-66x); Scratch-MLP (40
    Adam steps of a ResNet-18, 8 epochs) >= 1.4x from its first two epochs' mean to its last two's
    (measured 2.0x, 1.7x and 2.5x at seeds 0-2 on an AMX machine, where 20 steps gave 0.949 -> 0.644,
    1.47x, on the first to last epoch); Scratch-RNN's GMM NLL >= 0.5 nats down (measured 2.6 -> 1.0)."""
    for mid in ("dvk-mlp", "cls-mlp", "clsgem-mlp"):
        assert trained[mid][0] / trained[mid][-1] >= 10, (mid, trained[mid])
    scratch = trained["scratch-mlp"]
    assert len(scratch) == 8 and np.mean(scratch[:2]) / np.mean(scratch[-2:]) >= 1.4, scratch
    assert trained["scratch-rnn"][0] - trained["scratch-rnn"][-1] >= 0.5, trained["scratch-rnn"]


def test_baselines_evaluate_closed_loop_and_join_the_comparison(chain, trained):
    res = chain["results"]
    run("05_evaluate.py", "--preset", "tiny", "--runs", chain["runs"], "--results", res, "--methods",
        "scratch-rnn", "clsgem-mlp", "--rollouts", 1, "--horizon", 12, "--no-train")
    for mid in ("scratch-rnn", "clsgem-mlp"):
        data = json.loads((res / f"inter_{mid}.json").read_text())
        rollouts = data["objects"]["inter/ACE_Coffee_Mug_Kristen_16_oz_cup"]["seeds"]["0"]
        assert len(rollouts) == 1 and rollouts[0]["steps"] == 12 and "error" not in rollouts[0]
    table = (res / "inter_comparison.md").read_text()
    assert "| Split | Object | DVK-MLP | [CLS]+GeM-MLP | Scratch-RNN | Expert ceiling |" in table
    assert (res / "inter_box_all.png").stat().st_size > 1000 and (res / "inter_delta.png").stat().st_size > 1000


def fake_results(out, method, train_rates, test_rates):
    objs = {}
    for role, rates in (("train", train_rates), ("test", test_rates)):
        for i, r in enumerate(rates):
            objs[f"inter/{role}{i}"] = dict(name=f"{role} obj {i}", folder=f"{role}{i}", group="inter", role=role,
                                            seeds={"0": [dict(yaw_deg=36.0 * k, success=k < 10 * r, steps=1)
                                                         for k in range(10)]})
    C.save_json_atomic(out / f"inter_{method}.json", dict(benchmark="inter", method=method, preset="cpu", rollouts=10,
                                                          horizon=200, seeds=[0], objects=objs))


def test_comparison_marks_best_and_second_and_ablations_are_differences(tmp_path):
    fake_results(tmp_path, "dvk-mlp", [0.6], [0.4, 0.4])
    fake_results(tmp_path, "scratch-mlp", [0.8], [0.2, 0.2])
    fake_results(tmp_path, "cls-mlp", [0.5], [0.3, 0.3])
    C.write_comparison(tmp_path, "inter", {})
    rows = {line.split("|")[1].strip() + line.split("|")[2].strip(): [c.strip() for c in line.strip("|").split("|")][2:5]
            for line in (tmp_path / "inter_comparison.md").read_text().splitlines() if line.startswith("|") and "/" in line}
    # columns: DVK-MLP, [CLS]-MLP, Scratch-MLP; lifts pooled over objects, 95% Wilson: 6/10 -> 31-83 %, ...
    assert rows["Train Avg."] == ["*60.0 (6/10, 31-83)*", "50.0 (5/10, 24-76)", "**80.0 (8/10, 49-94)**"]
    assert rows["Out-Of-Distribution Avg."] == ["**40.0 (8/20, 22-61)**", "*30.0 (6/20, 15-52)*", "20.0 (4/20, 8-42)"]
    assert "| [CLS]-MLP | -10.0 | -10.0 |" in (tmp_path / "ablation.md").read_text()
    # the gaps with Newcombe's interval (Wilson 8/10: 49-94, 6/10: 31-83 -> +20 [-18.7, +52.1]): no lead
    text = (tmp_path / "inter_comparison.md").read_text()
    assert "- Scratch-MLP minus DVK-MLP: train 8/10 against 6/10: +20.0 [-18.7, +52.1], out-of-distribution " \
           "4/20 against 8/20: -20.0 [-44.5, +8.2]\n" in text
    far = tmp_path / "far"                    # 10/10 against 0/10 on the training object: a lead
    fake_results(far, "dvk-mlp", [1.0], [0.4]), fake_results(far, "scratch-mlp", [0.0], [0.4])
    C.write_comparison(far, "inter", {})
    assert "train 0/10 against 10/10: -100.0 [-100.0, -60.7] (excludes 0), out-of-distribution 4/10 against 4/10: " \
           "+0.0 [" in (far / "inter_comparison.md").read_text()
    # only the rollouts both ran: DVK-MLP's second seed (all lifted) is left out of the gap
    r = json.loads((far / "inter_dvk-mlp.json").read_text())
    for e in r["objects"].values():
        e["seeds"]["1"] = [dict(yaw_deg=36.0 * k, success=True, steps=1) for k in range(10)]
    C.save_json_atomic(far / "inter_dvk-mlp.json", r)
    C.write_comparison(far, "inter", {})
    assert "out-of-distribution 4/10 against 4/10: +0.0 [" in (far / "inter_comparison.md").read_text()
    assert (tmp_path / "inter_delta.png").exists() and (tmp_path / "inter_box_all.png").exists()


def test_pretrained_encoder_without_weights_is_one_clear_line(chain, tmp_path, monkeypatch):
    monkeypatch.setenv("DVK_CACHE", str(tmp_path))
    r = run("04_train_bc.py", "--preset", "tiny", "--encoder", "vc1", "--demos", chain["demos"], "--features",
            chain["features"], "--references", chain["features"] / "references.npz", "--runs", tmp_path, ok=False)
    one_line_error(r, "vc1_vitb.pth", "https://dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth")


def test_method_ids_name_the_ablation():
    assert C.method_id("dvk", "mlp") == "dvk-mlp" and C.method_id("cls_gem", "mlp") == "clsgem-mlp"
    assert C.method_id("dvk", "mlp", 25, 12) == "dvk-mlp-M25m12" and C.method_id("scratch", "rnn", 25, 12) == "scratch-rnn"
    assert [C.method_label(m) for m in ("dvk-mlp-M400m200", "clsgem-mlp", "scratch-rnn", "vc1-mlp")] == \
        ["DVK-MLP M=400/m=200", "[CLS]+GeM-MLP", "Scratch-RNN", "VC-1-MLP"]
    assert C.is_ablation("dvk-mlp-M25m12") and C.is_ablation("cls-mlp")
    assert not C.is_ablation("dvk-mlp") and not C.is_ablation("scratch-mlp")


def test_unknown_method_is_one_clear_line(tmp_path):
    r = run("05_evaluate.py", "--preset", "tiny", "--runs", tmp_path, "--results", tmp_path, "--methods", "scratch-mpl",
            ok=False)
    one_line_error(r, "'scratch-mpl'")


def test_comparison_puts_the_papers_numbers_beside_ours(tmp_path):
    """Tables I-II's DVK-MLP and Scratch-MLP numbers, per object, per intra fold and averaged."""
    for bench, objs in (("inter", [("inter", "train", "Mug D"), ("inter", "test", "Hammer")]),
                        ("intra", [("fold0", "train", "Mug B"), ("fold0", "test", "Mug A")])):
        for method in ("dvk-mlp", "scratch-mlp", "cls-mlp"):
            entries = {f"{g}/{n}": dict(name=n, folder=n, group=g, role=role,
                                        seeds={"0": [dict(yaw_deg=36.0 * k, success=k < 3, steps=1)
                                                      for k in range(10)]})
                       for g, role, n in objs}
            C.save_json_atomic(tmp_path / f"{bench}_{method}.json", dict(benchmark=bench, method=method, preset="cpu",
                                                                          rollouts=10, horizon=200, seeds=[0], objects=entries))
        C.write_comparison(tmp_path, bench, {})
    inter = (tmp_path / "inter_comparison.md").read_text()
    assert "| Expert ceiling | Paper DVK-MLP | Paper Scratch-MLP |" in inter          # no paper column for [CLS]-MLP
    assert inter.count(" | 52.0 | 43.3 |") == 1 and " | 50.7 | 58.7 |" in inter          # Mug D; Hammer
    assert " | | 75.6 | 66.7 |" in inter and " | | 28.2 | 24.9 |" in inter               # the averages
    intra = (tmp_path / "intra_comparison.md").read_text()
    # fold 0 holds out Mug A: the paper's (B, C, D) fold trains at 61.8 / 53.6, and Mug A lifts 44.0 / 14.0
    assert " | 61.8 (fold avg.) | 53.6 (fold avg.) |" in intra and " | 44.0 | 14.0 |" in intra
    assert " | | 45.7 | 31.2 |" in intra
