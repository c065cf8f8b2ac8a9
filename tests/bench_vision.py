"""Benchmarks of the vision section: the ViT forward against this CPU's matmul roofline and timm,
batch invariance, the image-encoder training step, and K-Means vs faiss.

    python tests/bench_vision.py --skip-kmeans                       # ViT: roofline, ours, timm if installed
    python tests/bench_vision.py --skip-kmeans --baseline 0e01b5b     # + the ViT of a git revision, same run
    python tests/bench_vision.py --skip-vit --skip-kmeans --train --baseline 0e01b5b   # training step
    python tests/bench_vision.py --skip-vit --skip-kmeans --invariance # which row counts change oneDNN's sums
    python tests/bench_vision.py --skip-vit --faiss-python /tmp/faissvenv/bin/python   # K-Means

Every timing is the best of --repeats runs with the variants interleaved (all see the same machine
load). timm and faiss are no project dependencies: timm is found on --timm-path (e.g. `pip install
--no-deps --target /tmp/timm timm torchvision==0.28.0`; the PyPI torchvision wheel is built for CUDA
torch, its C++ ops do not load on the CPU wheel and timm's ViT does not need them); faiss runs in the
python of a separate venv (--faiss-python).
"""
import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
import types

import numpy as np
import torch
import torch.nn.functional as F

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from common import kmeans, _best_centroid  # noqa: E402

FAISS_SNIPPET = r"""
import sys, time, json, numpy as np, faiss
x = np.load(sys.argv[1]); k, niter, full = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
x = np.array(x, dtype=np.float32, order="C", copy=True)  # writable: normalize_L2 is in place
faiss.normalize_L2(x)
faiss.omp_set_num_threads(int(sys.argv[5]))
km = faiss.Kmeans(x.shape[1], k, niter=niter, spherical=True, seed=0, verbose=False,
                  max_points_per_centroid=(len(x) // k + 1) if full else 256)
t = time.perf_counter(); km.train(x); dt = time.perf_counter() - t
np.save(sys.argv[6], km.centroids)
print(json.dumps({"seconds": dt, "faiss": faiss.__version__}))
"""


def load_revision(rev):
    """common.py of git revision `rev` as module common_<rev> (for before/after in one run)."""
    src = subprocess.run(["git", "show", f"{rev}:common.py"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(), f"common_{rev}.py")
    open(path, "w").write(src)
    spec = importlib.util.spec_from_file_location(f"common_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def import_timm(path):
    """timm from `path` (or the environment), None with the reason printed when it is absent."""
    if path:
        sys.path.insert(0, path)
    sys.modules.setdefault("torchvision._meta_registrations", types.ModuleType("torchvision._meta_registrations"))
    try:
        import timm
        return timm
    except Exception as e:  # noqa: BLE001 (benchmark-only, any import failure means "no timm")
        print(f"timm not benchmarked ({type(e).__name__}: {str(e)[:120]})")
        return None


def best_of(fns, repeats):
    """{name: best seconds} over `repeats` rounds, the functions interleaved; one warm-up round."""
    best = {k: float("inf") for k in fns}
    for r in range(repeats + 1):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            if r:
                best[k] = min(best[k], time.perf_counter() - t)
    return best


def vit_flops(T, C=384, depth=12, hidden=1536):
    """(linear FLOPs, attention-matmul FLOPs) of one frame of T tokens through the ViT-S."""
    return 2 * T * (C * 3 * C + C * C + 2 * C * hidden) * depth, 4 * T * T * C * depth


def roofline(B, T, dtype, repeats):
    """GFLOP/s of the four linear shapes at B*T rows: plain F.linear and oneDNN's linear."""
    import common as C
    g = torch.Generator().manual_seed(0)
    shapes = [(384, 1152), (384, 384), (384, 1536), (1536, 384)]            # (K, N)
    W = [(0.02 * torch.randn(n, k, generator=g)).to(dtype) for k, n in shapes]
    b = [torch.zeros(n, dtype=dtype) for _, n in shapes]
    X = {k: torch.randn(B * T, k, generator=g).to(dtype) for k in (384, 1536)}
    fns = {"F.linear": lambda: [F.linear(X[k], w, bb) for (k, _), w, bb in zip(shapes, W, b)]}
    if C._MKLDNN_LINEAR:
        fns["oneDNN"] = lambda: [torch.ops.mkldnn._linear_pointwise(X[k], w, bb, "none", [], "")
                                 for (k, _), w, bb in zip(shapes, W, b)]
    flops = 2 * B * T * sum(k * n for k, n in shapes)
    return {k: flops / s for k, s in best_of(fns, repeats).items()}


@torch.inference_mode()
def bench_vit(batch, sizes, repeats, baseline, timm_path, compile_, frames_npz):
    """ms per frame of forward_features, against the roofline measured in the same run."""
    import common as C
    timm = import_timm(timm_path)
    models = {dt: C.load_vit("dinov2_vits14_imgfocus", dtype=dt)[0] for dt in (torch.bfloat16, torch.float32)}
    base = {dt: baseline.load_vit("dinov2_vits14_imgfocus", dtype=dt)[0] for dt in models} if baseline else None
    for size in sizes:
        T = 1 + (size // 14) ** 2
        lin, att = vit_flops(T)
        x32 = torch.randn(batch, 3, size, size, generator=torch.Generator().manual_seed(0))
        for dt in (torch.bfloat16, torch.float32):
            name, x = str(dt).split(".")[1], x32.to(dt)
            fns = {"ours": lambda: models[dt].forward_features(x),
                   "ours keys-only": lambda: models[dt].forward_features(x, tokens=False)}
            if compile_ and dt == torch.bfloat16:   # (inductor cannot lower fast_features' explicit
                oc = torch.compile(models[dt].reference_features)   # oneDNN ops: it gets the modules)
                fns["ours modules compiled"] = lambda: oc(x)
            if base:
                fns["baseline"] = lambda: base[dt].forward_features(x)
            if timm and dt == torch.bfloat16:
                tm = timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=size).eval().to(dt)
                fns["timm eager"] = lambda: tm.forward_features(x)
                if compile_:
                    tc = torch.compile(tm.forward_features)
                    fns["timm compiled"] = lambda: tc(x)
            if dt == torch.bfloat16:
                bench_attention(batch, T, repeats)
            rates = roofline(batch, T, dt, repeats)
            for k in [k for k in fns if "compiled" in k]:
                try:
                    fns[k]()                                 # compiles (minutes)
                except Exception as e:  # noqa: BLE001
                    print(f"  {k}: failed ({type(e).__name__}: {str(e).splitlines()[0][:100]})")
                    del fns[k]
            best = best_of(fns, repeats)
            print(f"{size} px ({T} tokens), batch {batch}, {name}, {torch.get_num_threads()} thread(s): "
                  f"{(lin + att) / 1e9:.1f} GFLOP/frame; linears " +
                  ", ".join(f"{k} {v / 1e9:.0f} GFLOP/s (roofline {1e3 * (lin + att) / v:.1f} ms/frame)"
                            for k, v in rates.items()), flush=True)
            for k, s in best.items():
                ms = 1e3 * s / batch
                vs = "  ".join(f"{ms / (1e3 * (lin + att) / v):.2f}x {r}" for r, v in rates.items())
                rel = "".join(f", speed-up {best[o] / s:.2f}x vs {o}" for o in ("baseline", "timm eager", "timm compiled")
                              if o in best and o != k and k.startswith("ours"))
                print(f"  {k:15s} {ms:7.1f} ms/frame  ({vs} roofline{rel})", flush=True)
    if frames_npz:
        agreement(models, frames_npz)


def agreement(models, frames_npz):
    """bf16 vs float32 on real frames: per-patch key cosine, per-image saliency cosine and max diff."""
    import common as C
    images = np.load(frames_npz)["images"]
    images = images[np.linspace(0, len(images) - 1, 32).astype(int)]
    k32, s32 = C.extract_features(models[torch.float32], images, 224, show_progress=False)
    k16, s16 = C.extract_features(models[torch.bfloat16], images, 224, show_progress=False)
    cos = F.cosine_similarity(torch.from_numpy(k16).float(), torch.from_numpy(k32).float(), dim=-1)
    a, b = torch.from_numpy(s16).float().flatten(1), torch.from_numpy(s32).float().flatten(1)
    print(f"bf16 vs fp32 on {len(images)} frames of {frames_npz}: keys cosine per patch min {cos.min():.5f} "
          f"(mean {cos.mean():.5f}); saliency cosine per image min {F.cosine_similarity(a, b).min():.5f}, "
          f"max abs diff {(a - b).abs().max():.4f}")


@torch.inference_mode()
def bench_attention(B, T, repeats, H=6, d=64):
    """One block's attention core, bf16: SDPA on views of the qkv output (what ViT.fast_features
    runs) against batched bf16 matmuls (q k.T, softmax, @ v), whole batch and one frame at a time."""
    qkv = torch.randn(B, T, 3 * H * d, generator=torch.Generator().manual_seed(0)).bfloat16()

    def heads(z):                                            # -> q, k, v, each b x H x T x d views
        return z.view(len(z), T, 3, H, d).permute(2, 0, 3, 1, 4).unbind(0)

    def matmuls(z):
        q, k, v = heads(z)
        return ((q @ k.transpose(-2, -1)) * d ** -0.5).softmax(-1) @ v

    fns = {"SDPA": lambda: F.scaled_dot_product_attention(*heads(qkv)),
           "bf16 matmuls": lambda: matmuls(qkv),
           "bf16 matmuls per frame": lambda: [matmuls(qkv[i:i + 1]) for i in range(B)]}
    best = best_of(fns, repeats)
    flops = 4 * B * H * T * T * d
    print("  attention core, one block: " + ", ".join(f"{k} {1e3 * v:.1f} ms ({flops / v / 1e9:.0f} GFLOP/s)"
                                                      for k, v in best.items()), flush=True)


@torch.inference_mode()
def bench_invariance():
    """Row counts M at which a row of oneDNN's bf16 linear differs from the same row at M = 4112."""
    import common as C
    g = torch.Generator().manual_seed(0)
    for K, N in ((384, 1152), (384, 384), (384, 1536), (1536, 384)):
        W, b = (0.02 * torch.randn(N, K, generator=g)).bfloat16(), torch.zeros(N).bfloat16()
        X = torch.randn(4112, K, generator=g).bfloat16()
        ref = C.linear(X, W, b)
        bad = [M for M in range(1, 1300) if not torch.equal(C.linear(X[:M], W, b), ref[:M])]
        spans, start = [], None
        for i, M in enumerate(bad):
            start = M if start is None else start
            if i + 1 == len(bad) or bad[i + 1] != M + 1:
                spans.append(f"{start}..{M}")
                start = None
        print(f"linear {K} -> {N}: rows differ from the 4112-row call at M = {', '.join(spans) or 'none'} (of 1..1299)")


def bench_train(batch, repeats, baseline):
    """One Adam step of the Scratch encoder (ResNet-18 + spatial softmax, 84 px frames, 76 crops)
    + a linear head, bf16 autocast and fp32 (the two values of --matmul-dtype, common.ImageEncoder):
    this revision (fused Adam, as 04) and, with --baseline, that revision (its Adam) in the same run."""
    import common as C
    images = torch.randint(0, 256, (batch, 84, 84, 3), dtype=torch.uint8)
    revs = {"ours": (C, True)} | ({"baseline": (baseline, False)} if baseline else {})
    for name, dt in (("bf16 autocast", torch.bfloat16), ("fp32", torch.float32)):
        fns, losses = {}, {}
        for rev, (mod, fused) in revs.items():
            mod._MATMUL_DTYPE = dt                           # what --matmul-dtype sets for ImageEncoder
            torch.manual_seed(0)
            enc, head = mod.ImageEncoder("scratch").train(), torch.nn.Linear(64, 4)
            opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=1e-3, fused=fused)

            def step(enc=enc, head=head, opt=opt, rev=rev):
                torch.manual_seed(1)                         # the same crops for every revision
                loss = head(enc(images)).pow(2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.setdefault(rev, []).append(round(loss.item(), 5))
            fns[rev] = step
        best = best_of(fns, repeats)
        for rev, s in best.items():
            rel = f", speed-up {best['baseline'] / s:.2f}x vs baseline" if rev != "baseline" and "baseline" in best else ""
            print(f"train step, batch {batch}, {name}, {rev:8s}: {1000 * s:5.0f} ms{rel}; losses {losses[rev]}", flush=True)
        for mod, _ in revs.values():
            mod._MATMUL_DTYPE = None


def sphere_mixture(n, d, centres, seed=0, noise=0.1):
    """n points around `centres` random unit directions (Gaussian noise, std noise per dim)."""
    g = torch.Generator().manual_seed(seed)
    C = F.normalize(torch.randn(centres, d, generator=g), dim=1)
    x = torch.empty(n, d)
    for i in range(0, n, 100_000):
        m = min(100_000, n - i)
        x[i:i + m] = C[torch.randint(centres, (m,), generator=g)] + noise * torch.randn(m, d, generator=g)
    return x


def exact_inertia(x, C):
    xn = F.normalize(x, dim=1)
    _, cos = _best_centroid(xn, xn, F.normalize(torch.as_tensor(C).float(), dim=1), 65536)
    return float((1 - cos.double()).sum())


def bench_kmeans(n, d, k, iters, centres, threads, faiss_python, repeats=2):
    """Seconds (best of `repeats`, methods interleaved so that all see the same machine load) and
    inertia (ours, computed exactly on all n points, for every method's final centroids)."""
    x = sphere_mixture(n, d, centres)
    print(f"kmeans data: {n} x {d}, mixture of {centres} gaussians on the sphere; k={k}, {iters} iters, "
          f"{threads} threads, best of {repeats}", flush=True)
    tmp = tempfile.TemporaryDirectory()
    xp, cp, sp = (os.path.join(tmp.name, f) for f in ("x.npy", "c.npy", "s.py"))
    if faiss_python:
        np.save(xp, x.numpy())
        open(sp, "w").write(FAISS_SNIPPET)

    def run_dvk(dt):
        def run():
            t = time.perf_counter()
            r = kmeans(x, k, iters=iters, seed=0, matmul_dtype=dt)
            return time.perf_counter() - t, r.centroids, f"{r.iterations} iters, {r.reseeded} re-seeded"
        return run

    def run_faiss(full):
        def run():
            res = subprocess.run([faiss_python, sp, xp, str(k), str(iters), str(int(full)),
                                  str(threads), cp], capture_output=True, text=True)
            if res.returncode:
                raise RuntimeError(f"faiss failed (rc {res.returncode}): {res.stderr.strip()[-300:]}")
            info = json.loads(res.stdout.strip().splitlines()[-1])
            return info["seconds"], np.load(cp), f"faiss {info['faiss']}, {iters} iters"
        return run

    methods = {"dvk (bf16 matmul assign)": run_dvk(torch.bfloat16),
               "dvk (fp32)": run_dvk(torch.float32)}
    if faiss_python:
        methods["faiss (all points)"] = run_faiss(True)
        methods["faiss (default: 256 pts/centroid)"] = run_faiss(False)
    out = {}
    for rep in range(repeats):
        for name, run in methods.items():
            sec, C, note = run()
            best = min(sec, out[name][0]) if name in out else sec
            out[name] = (best, exact_inertia(x, C), note)
            print(f"  [{rep}] {name:30s} {sec:7.2f} s  inertia {out[name][1]:.1f}  ({note})", flush=True)
    base = out.get("faiss (all points)")
    print("summary (best time):")
    for name, (sec, inert, note) in out.items():
        rel = f", time x{sec / base[0]:.2f}, inertia {100 * (inert / base[1] - 1):+.2f}% vs faiss " \
              f"(all points)" if base else ""
        print(f"  {name:30s} {sec:7.2f} s  inertia {inert:.1f}{rel}")
    tmp.cleanup()
    return out




if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (stage 05 runs the ViT on 1)")
    ap.add_argument("--batch", type=int, default=16, help="ViT: frames per forward")
    ap.add_argument("--train-batch", type=int, default=32, help="--train: batch size (cpu preset: 32)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[224, 448], help="ViT input sides (multiples of 14)")
    ap.add_argument("--repeats", type=int, default=3, help="timed rounds (best of), variants interleaved")
    ap.add_argument("--baseline", default=None, help="git revision whose common.py is timed beside this one")
    ap.add_argument("--timm-path", default=None, help="folder holding timm (pip install --no-deps --target)")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of our and timm's forward")
    ap.add_argument("--frames", default=None, help="a stage-01 demo .npz: bf16 vs fp32 agreement on its frames")
    ap.add_argument("--skip-vit", action="store_true")
    ap.add_argument("--invariance", action="store_true", help="scan the row counts that change oneDNN's linear")
    ap.add_argument("--train", action="store_true", help="time an image-encoder training step")
    ap.add_argument("--skip-kmeans", action="store_true")
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--centres", type=int, default=200)
    ap.add_argument("--faiss-python", default=None, help="python of a venv with faiss-cpu")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, {a.threads} thread(s), "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}", flush=True)
    baseline = load_revision(a.baseline) if a.baseline else None
    if not a.skip_vit:
        bench_vit(a.batch, a.sizes, a.repeats, baseline, a.timm_path, a.compile, a.frames)
    if a.invariance:
        bench_invariance()
    if a.train:
        bench_train(a.train_batch, a.repeats + 2, baseline)
    if not a.skip_kmeans:
        bench_kmeans(a.n, 384, a.k, a.iters, a.centres, a.threads, a.faiss_python, a.repeats)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    sys.exit(0)
