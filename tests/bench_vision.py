"""Benchmarks of the vision section: feature extraction speed and K-Means vs faiss.

    python tests/bench_vision.py                      # both parts
    python tests/bench_vision.py --skip-extract --faiss-python /tmp/faissvenv/bin/python
    python tests/bench_vision.py --train --skip-extract --skip-kmeans   # image-encoder training step

faiss is no project dependency: pass the python of a separate venv that has faiss-cpu.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from common import extract_features, kmeans, load_vit, _best_centroid  # noqa: E402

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


def bench_extract(frames, threads):
    model32, info = load_vit("dinov2_vits14_imgfocus")
    images = np.random.default_rng(0).integers(0, 256, (frames, 224, 224, 3), dtype=np.uint8)
    rows = []
    for dtype in (torch.float32, torch.bfloat16):
        model = model32.to(dtype) if dtype != torch.float32 else model32
        for bs in (16, 1):
            n = frames if bs == 16 else max(4, frames // 4)
            extract_features(model, images[:bs], 224, batch_size=bs, show_progress=False)  # warm-up
            t = time.perf_counter()
            extract_features(model, images[:n], 224, batch_size=bs, show_progress=False)
            dt = time.perf_counter() - t
            rows.append((str(dtype).split(".")[1], bs, n / dt))
            print(f"extract dinov2_vits14_imgfocus 224px (16x16) {rows[-1][0]:8s} batch {bs:2d}: "
                  f"{n / dt:6.2f} img/s ({1000 * dt / n:.0f} ms/img, {threads} threads)", flush=True)
        model32 = model32.float()
    return rows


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


def bench_train(batch, repeats):
    """One Adam step of the Scratch encoder (ResNet-18 + spatial softmax, 84 px frames, 76 crops)
    + a linear head, fp32 vs bf16 autocast (what common.ImageEncoder picks on a CPU with fast bf16)."""
    import common as C
    images = torch.randint(0, 256, (batch, 84, 84, 3), dtype=torch.uint8)
    for name, dt in (("fp32", torch.float32), ("bf16 autocast", torch.bfloat16)):
        C._MATMUL_DTYPE = dt                                 # force the choice ImageEncoder makes
        torch.manual_seed(0)
        enc, head = C.ImageEncoder("scratch").train(), torch.nn.Linear(64, 4)
        opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=1e-3)
        times = []
        for _ in range(repeats + 1):                         # the first step is a warm-up
            t = time.perf_counter()
            loss = head(enc(images)).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t)
        print(f"train step, batch {batch}, {name}: {1000 * np.median(times[1:]):.0f} ms (median of {repeats})")
    C._MATMUL_DTYPE = None


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--centres", type=int, default=200)
    ap.add_argument("--faiss-python", default=None, help="python of a venv with faiss-cpu")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-extract", action="store_true")
    ap.add_argument("--skip-kmeans", action="store_true")
    ap.add_argument("--train", action="store_true", help="also time an image-encoder training step")
    ap.add_argument("--batch", type=int, default=32, help="--train: batch size (cpu preset: 32)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if not a.skip_extract:
        bench_extract(a.frames, a.threads)
    if a.train:
        bench_train(a.batch, a.repeats + 3)
    if not a.skip_kmeans:
        bench_kmeans(a.n, 384, a.k, a.iters, a.centres, a.threads, a.faiss_python, a.repeats)
    sys.exit(0)
