"""Tests of the pretrained-weight baselines: ResNet trunk, published checkpoint layouts, errors.

The published layouts are generated here from the architectures' published descriptions (torchvision
resnet18/50, the MAE/timm ViT-B/16 and each project's nesting), not from our modules, and checked
against the published parameter counts before anything is loaded into our models.
"""
import math

import pytest
import torch
import torch.nn.functional as F

import common as P
from common import DVKError

TV_RESNET = {18: (False, (2, 2, 2, 2)), 50: (True, (3, 4, 6, 3))}   # (bottleneck, blocks per layer)
BN_STATS = ("running_mean", "running_var", "num_batches_tracked")
MAE_EXTRA = {"mask_token": (1, 1, 512), "decoder_embed.weight": (512, 768), "decoder_embed.bias": (512,),
             "decoder_pos_embed": (1, 197, 512), "decoder_blocks.0.norm1.weight": (512,),
             "decoder_blocks.7.mlp.fc2.weight": (512, 2048), "decoder_norm.weight": (512,),
             "decoder_pred.weight": (768, 512), "decoder_pred.bias": (768,)}


# --- published layouts, from the architecture descriptions --------------------------------------

def torchvision_resnet_keys(depth: int, fc: bool = True) -> dict:
    """torchvision resnet{depth}().state_dict(): key -> shape (num_batches_tracked: a 0-d long)."""
    bottleneck, n_blocks = TV_RESNET[depth]
    spec = {}

    def conv_bn(conv, bn, c_out, c_in, k):
        spec[conv + ".weight"] = (c_out, c_in, k, k)
        spec.update({f"{bn}.{s}": (c_out,) for s in ("weight", "bias", "running_mean", "running_var")})
        spec[bn + ".num_batches_tracked"] = ()

    conv_bn("conv1", "bn1", 64, 3, 7)
    c_in = 64
    for layer, (n, w) in enumerate(zip(n_blocks, (64, 128, 256, 512)), 1):
        for b in range(n):
            p = f"layer{layer}.{b}."
            plan = [(w, c_in, 1), (w, w, 3), (4 * w, w, 1)] if bottleneck else [(w, c_in, 3), (w, w, 3)]
            for j, (o, i, k) in enumerate(plan, 1):
                conv_bn(f"{p}conv{j}", f"{p}bn{j}", o, i, k)
            c_out = plan[-1][0]
            if b == 0 and (layer > 1 or c_in != c_out):
                conv_bn(p + "downsample.0", p + "downsample.1", c_out, c_in, 1)
            c_in = c_out
    if fc:
        spec.update({"fc.weight": (1000, c_in), "fc.bias": (1000,)})
    return spec


def mae_vitb16_keys() -> dict:
    """MAE / timm ViT-B/16 encoder at 224 (no head): key -> shape."""
    D, H = 768, 3072
    spec = {"cls_token": (1, 1, D), "pos_embed": (1, 1 + 14 * 14, D),
            "patch_embed.proj.weight": (D, 3, 16, 16), "patch_embed.proj.bias": (D,)}
    for i in range(12):
        b = f"blocks.{i}."
        spec.update({b + "norm1.weight": (D,), b + "norm1.bias": (D,),
                     b + "attn.qkv.weight": (3 * D, D), b + "attn.qkv.bias": (3 * D,),
                     b + "attn.proj.weight": (D, D), b + "attn.proj.bias": (D,),
                     b + "norm2.weight": (D,), b + "norm2.bias": (D,),
                     b + "mlp.fc1.weight": (H, D), b + "mlp.fc1.bias": (H,),
                     b + "mlp.fc2.weight": (D, H), b + "mlp.fc2.bias": (D,)})
    spec.update({"norm.weight": (D,), "norm.bias": (D,)})
    return spec


def n_params(spec: dict) -> int:
    return sum(math.prod(s) for k, s in spec.items() if not k.endswith(BN_STATS))


def random_state_dict(spec: dict, seed: int = 0) -> dict:
    """Tensors of the spec's shapes, scaled so a forward pass stays finite (positive BN variances)."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, shape in spec.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(1000, dtype=torch.long)
        elif k.endswith("running_var"):
            sd[k] = 0.5 + torch.rand(shape, generator=g)
        else:
            fan_in = math.prod(shape[1:]) if len(shape) > 1 else 100
            sd[k] = torch.randn(shape, generator=g) / math.sqrt(fan_in)
    return sd


def published_blob(name: str, enc: dict) -> dict:
    """The saved object for `name`, in its project's layout, around the encoder state dict `enc`."""
    g = torch.Generator().manual_seed(1)
    if name == "sl_resnet50":   # torchvision: flat, with the ImageNet classifier
        return {**enc, "fc.weight": torch.randn(1000, 2048, generator=g), "fc.bias": torch.zeros(1000)}
    if name == "dino_resnet50":  # flat, fc = Identity at save time
        return dict(enc)
    if name == "r3m":           # {'r3m': DataParallel(R3M).state_dict()} + language head
        sd = {"module.convnet." + k: v for k, v in enc.items()}
        sd["module.lang_enc.model.embeddings.word_embeddings.weight"] = torch.randn(30, 8, generator=g)
        sd["module.lang_rew.pred.0.weight"] = torch.randn(4, 8, generator=g)
        return {"r3m": sd, "global_step": 1500000}
    mae = {**enc, **{k: torch.randn(s, generator=g) for k, s in MAE_EXTRA.items()}}
    if name == "mvp":           # checkpoint['model'] (read strict=False upstream)
        return {"model": mae}
    if name == "vc1":           # checkpoint['model'], MAE training checkpoint with the decoder
        return {"model": mae, "epoch": 182}
    if name == "soup":          # checkpoint['features'] (or ['model'])
        return {"features": mae}
    raise KeyError(name)


@pytest.fixture(scope="module")
def encoders():
    """Encoder state dicts in the published key layouts (the ViT-B one is 86 M floats: made once)."""
    return {"resnet50": random_state_dict(torchvision_resnet_keys(50, fc=False), seed=2),
            "vit_b16": random_state_dict(mae_vitb16_keys(), seed=3)}


def save(path, blob):
    torch.save(blob, path)
    return str(path)


# --- the published numbers the specs above must reproduce ---------------------------------------

def test_layout_specs_match_published_parameter_counts():
    assert n_params(torchvision_resnet_keys(50)) == 25_557_032        # ResNet50_Weights num_params
    assert n_params(torchvision_resnet_keys(18)) == 11_689_512        # ResNet18_Weights num_params
    assert n_params(torchvision_resnet_keys(50, fc=False)) == 25_557_032 - (2048 * 1000 + 1000)
    assert n_params(mae_vitb16_keys()) == 85_798_656                  # ViT-B/16, no head
    assert len(torchvision_resnet_keys(50)) == 320                    # 161 params + 159 BN buffers


# --- ResNet trunk ------------------------------------------------------------------------------

@pytest.mark.parametrize("depth, n, out", [(18, 11_176_512, 512), (50, 23_508_032, 2048)])
def test_resnet_trunk_has_torchvision_keys(depth, n, out):
    model = P.ResNet(depth)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == torchvision_resnet_keys(depth, fc=False)            # no avgpool, no fc
    assert sum(p.numel() for p in model.parameters()) == n
    assert model.out_channels == out


def test_resnet18_at_robomimic_crop():
    model = P.ResNet(18)
    assert model(torch.randn(2, 3, 76, 76)).shape == (2, 512, 3, 3)  # 84 -> 76 random crop
    assert all(p.requires_grad for p in model.parameters())          # trainable from scratch


def test_resnet_init_is_torchvisions():
    model = P.ResNet(18)
    for conv, fan_out in ((model.conv1, 64 * 7 * 7), (model.layer4[1].conv2, 512 * 3 * 3)):
        assert conv.weight.std().item() == pytest.approx(math.sqrt(2 / fan_out), rel=0.05)
        assert abs(conv.weight.mean().item()) < 0.1 * math.sqrt(2 / fan_out)
    for bn in (model.bn1, model.layer3[0].downsample[1]):
        assert torch.equal(bn.weight, torch.ones_like(bn.weight))
        assert torch.equal(bn.bias, torch.zeros_like(bn.bias))
    with pytest.raises(ValueError):
        P.ResNet(34)


def functional_resnet(sd, x, depth):
    """torchvision's forward (v1.5: stride on the 3x3), written with F.* on a state dict."""
    bottleneck, n_blocks = TV_RESNET[depth]

    def bn(t, p):
        return F.batch_norm(t, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"],
                            sd[p + ".bias"], training=False, eps=1e-5)

    x = F.max_pool2d(F.relu(bn(F.conv2d(x, sd["conv1.weight"], stride=2, padding=3), "bn1")), 3, 2, 1)
    for layer, n in enumerate(n_blocks, 1):
        for b in range(n):
            p, s = f"layer{layer}.{b}.", (2 if b == 0 and layer > 1 else 1)
            strides = (1, s, 1) if bottleneck else (s, 1)
            y = x
            for j, st in enumerate(strides, 1):
                w = sd[f"{p}conv{j}.weight"]
                y = bn(F.conv2d(y, w, stride=st, padding=w.shape[-1] // 2), f"{p}bn{j}")
                y = F.relu(y) if j < len(strides) else y
            if p + "downsample.0.weight" in sd:
                x = bn(F.conv2d(x, sd[p + "downsample.0.weight"], stride=s), p + "downsample.1")
            x = F.relu(y + x)
    return x


@pytest.mark.parametrize("depth", [18, 50])
def test_resnet_forward_matches_functional_reference(depth, encoders):
    sd = encoders["resnet50"] if depth == 50 else random_state_dict(torchvision_resnet_keys(18, fc=False))
    model = P.ResNet(depth).eval()
    model.load_state_dict(sd, strict=True)
    x = torch.randn(2, 3, 64, 80)
    with torch.no_grad():
        got, ref = model(x), functional_resnet(sd, x, depth)
    assert got.shape == (2, model.out_channels, 2, 3)
    assert torch.allclose(got, ref, rtol=1e-4, atol=1e-5 * ref.abs().max().item())


# --- loading each published layout -------------------------------------------------------------

SPOT = {"resnet50": ("conv1.weight", "layer3.5.conv2.weight", "layer4.0.downsample.0.weight",
                     "layer4.2.bn3.running_var", "layer1.0.bn1.num_batches_tracked"),
        "vit_b16": ("cls_token", "pos_embed", "patch_embed.proj.weight", "blocks.0.attn.qkv.weight",
                    "blocks.11.mlp.fc2.bias", "norm.weight")}


FORWARD_CHECKED = ("sl_resnet50", "vc1")  # one per architecture: the others build the same class


@pytest.mark.parametrize("name", list(P.PRETRAINED))
def test_load_published_layout(name, encoders, tmp_path):
    spec = P.PRETRAINED[name]
    enc = encoders[spec["arch"]]
    path = save(tmp_path / "w.pth", published_blob(name, enc))
    model, info = P.load_pretrained(name, path)

    assert info["name"] == name and info["arch"] == spec["arch"] and info["source"] == path
    assert info["label"] == {"sl_resnet50": "SL", "dino_resnet50": "DINO", "r3m": "R3M", "mvp": "MVP",
                             "vc1": "VC-1", "soup": "Soup"}[name]
    assert info["mean"] == (0.485, 0.456, 0.406) and info["std"] == (0.229, 0.224, 0.225)
    assert info["image_size"] == 224
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    state = model.state_dict()
    assert not any(t.is_meta for t in state.values())             # everything came from the file
    for k in SPOT[spec["arch"]]:
        assert torch.equal(state[k], enc[k]), k

    n = sum(p.numel() for p in model.parameters())
    if spec["arch"] == "resnet50":
        assert n == 23_508_032 and info["out_channels"] == 2048
    else:
        assert n == 85_798_656 and info["embed_dim"] == 768
    if name in FORWARD_CHECKED:
        with torch.no_grad():
            y = model(torch.randn(2, 3, 224, 224))
            assert y.shape == ((2, 2048, 7, 7) if spec["arch"] == "resnet50" else (2, 768))
            assert torch.isfinite(y).all()
            if spec["arch"] == "vit_b16":  # off 224 the 14 x 14 position grid is resized
                assert model.pos_embed_for(8, 8).shape == (1, 65, 768)
                assert model(torch.randn(1, 3, 128, 128)).shape == (1, 768)


def test_soup_checkpoint_may_nest_under_model(tmp_path):
    """data4robotics' load_vit reads checkpoint['features'], else checkpoint['model']: the latter is
    found (the strict load then reports the keys, rather than a missing entry)."""
    path = save(tmp_path / "SOUP_1M_DH.pth", {"model": {"cls_token": torch.zeros(1, 1, 768)}})
    with pytest.raises(DVKError, match=r"missing keys \['blocks.0.attn.proj.bias'"):
        P.load_pretrained("soup", path)


def test_resnet_file_without_num_batches_tracked(encoders, tmp_path):
    """Files saved before PyTorch 0.4.1 have no num_batches_tracked; BatchNorm fills it with 0."""
    enc = {k: v for k, v in encoders["resnet50"].items() if not k.endswith("num_batches_tracked")}
    model, _ = P.load_pretrained("dino_resnet50", save(tmp_path / "w.pth", enc))
    assert model.layer2[0].bn1.num_batches_tracked.item() == 0
    assert not any(t.is_meta for t in model.state_dict().values())
    assert torch.equal(model.layer2[0].bn1.running_mean, enc["layer2.0.bn1.running_mean"])


# --- errors ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(P.PRETRAINED))
def test_missing_file_names_file_url_and_fix(name, tmp_path, monkeypatch):
    monkeypatch.setenv("DVK_CACHE", str(tmp_path / "cache"))
    spec = P.PRETRAINED[name]
    for weights in (None, str(tmp_path / "nowhere.pth")):
        with pytest.raises(DVKError) as e:
            P.load_pretrained(name, weights)
        msg = str(e.value)
        assert "\n" not in msg
        assert spec["file"].split("/")[-1] in msg and spec["url"] in msg
        assert "pass --weights PATH or copy it to " + str(tmp_path / "cache" / spec["file"]) in msg


def test_unknown_name_lists_choices():
    with pytest.raises(DVKError, match="unknown pretrained encoder 'clip'.*sl_resnet50.*soup"):
        P.load_pretrained("clip")


def test_renamed_key_is_rejected(encoders, tmp_path):
    enc = dict(encoders["resnet50"])
    enc["layer1.0.conv_1.weight"] = enc.pop("layer1.0.conv1.weight")
    with pytest.raises(DVKError) as e:
        P.load_pretrained("sl_resnet50", save(tmp_path / "w.pth", published_blob("sl_resnet50", enc)))
    msg = str(e.value)
    assert "\n" not in msg and "layer1.0.conv1.weight" in msg and "layer1.0.conv_1.weight" in msg


def test_r3m_key_outside_convnet_is_rejected(encoders, tmp_path):
    blob = published_blob("r3m", encoders["resnet50"])
    blob["r3m"]["convnet.conv1.weight"] = blob["r3m"].pop("module.convnet.conv1.weight")  # no DataParallel
    with pytest.raises(DVKError, match=r"missing keys \['conv1.weight'\].*unexpected keys \['convnet"):
        P.load_pretrained("r3m", save(tmp_path / "model.pt", blob))


def test_wrong_shape_and_wrong_nesting_are_rejected(encoders, tmp_path):
    enc = dict(encoders["resnet50"])
    enc["conv1.weight"] = torch.zeros(64, 3, 3, 3)
    with pytest.raises(DVKError, match="size mismatch for conv1.weight"):
        P.load_pretrained("dino_resnet50", save(tmp_path / "a.pth", enc))
    with pytest.raises(DVKError, match="no 'model' entry"):
        P.load_pretrained("vc1", save(tmp_path / "b.pth", {"state_dict": {"cls_token": torch.zeros(1)}}))
    with pytest.raises(DVKError, match="cannot read"):
        (tmp_path / "c.pth").write_bytes(b"not a torch file")
        P.load_pretrained("mvp", str(tmp_path / "c.pth"))


# --- the training-speed path of the image encoders ---------------------------------------------

def test_conv_as_gemm_equals_conv2d_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    for (c_in, c_out, k, stride, size) in ((16, 8, 3, 2, 5), (16, 8, 3, 1, 3), (16, 8, 1, 2, 5), (4, 6, 7, 2, 4)):
        conv = torch.nn.Conv2d(c_in, c_out, k, stride, padding=k // 2, bias=False)
        x = torch.randn(3, c_in, size, size + 1, generator=g, requires_grad=True)
        a, b = P.conv_as_gemm(x, conv.weight, stride, k // 2), conv(x)
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-5)
        ga = torch.autograd.grad(a.square().sum(), (x, conv.weight))
        gb = torch.autograd.grad(b.square().sum(), (x, conv.weight))
        assert all(torch.allclose(u, v, atol=1e-4) for u, v in zip(ga, gb))


def test_image_encoder_crops_each_image_and_normalises_as_written():
    """The batched uint8 crop + one-op normalisation = robomimic's crop per image of (x/255 - mean)/std."""
    images = torch.randint(0, 256, (5, 84, 84, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    enc = P.ImageEncoder("scratch").train()
    torch.manual_seed(3)
    off = torch.randint(0, 84 - 76 + 1, (5, 2))                       # the draw forward() makes
    x = images.permute(0, 3, 1, 2).float() / 255
    want = torch.stack([xi[:, i:i + 76, j:j + 76] for xi, (i, j) in zip(x, off.tolist())])
    want = (want - enc.mean) / enc.std
    seen = {}
    hook = enc.trunk.conv1.register_forward_pre_hook(lambda m, inp: seen.setdefault("x", inp[0].detach()))
    torch.manual_seed(3)
    enc(images)
    hook.remove()
    assert torch.allclose(seen["x"], want, atol=1e-5)
    assert seen["x"].is_contiguous(memory_format=torch.channels_last)
