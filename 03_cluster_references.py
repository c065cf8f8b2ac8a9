"""Stage 03 - reference features: K-Means on the bag of demo patch features + saliency vote
(paper Sec. IV "Reference Features Initialization").

1. The J x N x N 'key' descriptors of the training objects' demo frames (stage 02) form a bag of
   features, their image, time and object forgotten (paper Sec. IV, steps 1-2); --every k keeps
   every k-th frame of each object to bound the bag's size.
2. Spherical K-Means (cosine, k-means++) splits the bag into M candidate clusters (step 3).
3. Saliency vote (Amir et al.): image I votes for cluster j when the mean saliency of its patches
   in j, sal(S_j^I), exceeds tau; the m most voted centroids are the references F = {f_0..f_m-1}.
Then it draws two figures: the keypoints of a few demo frames (the patch closest to each f_k,
like paper Fig. 3) and one reference's cosine-similarity heatmap over several objects (Fig. 1).

    python 03_cluster_references.py --preset tiny                    # after 01 and 02 at --preset tiny
    python 03_cluster_references.py --preset cpu                     # Mug D, Pan, Screwdriver
    python 03_cluster_references.py --objects "Mug D" Pan Screwdriver --M 100 --m 50 --tau 0.065
    python 03_cluster_references.py --preset cpu --heatmap-objects "Mug A" Pan --heatmap-ref 3
    python 03_cluster_references.py --preset cpu --benchmark intra --fold 0   # Mugs B, C, D -> references_intra0.npz

Writes features/references.npz (--out):
    reference_features float32 m x 384   the kept centroids f_k, ranked by votes
    kept int64 m (cluster ids), votes int64 M, centroids float32 M x 384, cluster_sizes int64 M,
    M, m, tau, backbone, grid, image_size, objects, frames (J), every, inertia, kmeans_seconds,
    matmul_dtype (bf16 / fp32: K-Means' matmuls, --matmul-dtype)
and features/figures/keypoints.png, features/figures/similarity.png (--figures; intra:
features/references_intra<k>.npz and features/figures_intra<k>/).

--census tallies where the references' keypoints land (MuJoCo segmentation) over the expert's
episodes; with --oracle-references it tallies all M candidates and keeps the m that land on the
object most often: an oracle for the diagnosis (issue 11), not the paper's method.
    python 03_cluster_references.py --preset cpu --census --oracle-references features/references_oracle.npz
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import common as C

FEATURE_FIELDS = ("backbone", "grid", "image_size")   # must agree across objects


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(C.PRESETS), default="cpu", help="named size of the run (objects, --every)")
    p.add_argument("--objects", nargs="+", help="training objects (paper names or GSO folders); default: the preset's")
    p.add_argument("--benchmark", choices=["inter", "intra"], default="inter", help="intra: cluster one fold's "
                   "3 training mugs (the held-out mug's frames never enter the bag)")
    p.add_argument("--fold", type=int, default=0, help="intra only: fold 0..3 (test mug A..D left out)")
    p.add_argument("--features", type=Path, default=Path("features"), help="folder of stage 02's <folder>.npz")
    p.add_argument("--demos", type=Path, default=Path("demos"), help="folder of stage 01's <folder>.npz (figure images)")
    p.add_argument("--out", type=Path, help="output references file; default <features>/references.npz "
                   "(intra: <features>/references_intra<fold>.npz)")
    p.add_argument("--figures", type=Path, help="folder for the two PNGs; default: figures/ beside --out")
    p.add_argument("--M", type=int, default=C.M_CANDIDATES, help="M: K-Means candidate clusters (paper: 100)")
    p.add_argument("--m", type=int, default=C.M_KEEP, help="m: reference features kept, the most voted (paper: 50)")
    p.add_argument("--tau", type=float, default=C.TAU, help="tau: vote threshold on min-max normalised saliency (Amir et al.)")
    p.add_argument("--every", type=int, help="use every k-th frame of each object for the bag; default: the preset's")
    p.add_argument("--first-frames", type=int, help="instead of --every: the bag holds the first N frames of each "
                   "episode only (the scene before the arm comes near the object)")
    p.add_argument("--iters", type=int, default=20, help="K-Means Lloyd iterations (at most)")
    p.add_argument("--seed", type=int, default=0, help="K-Means seed (k-means++ draws)")
    C.add_matmul_dtype_arg(p)
    p.add_argument("--figure-frames", type=int, default=4, help="frames per object in the keypoint figure")
    p.add_argument("--heatmap-objects", nargs="+", help="objects of the similarity figure (need features and demos); "
                   "default: the training objects")
    p.add_argument("--heatmap-ref", type=int, help="which reference (rank by votes, 0: most voted) the similarity "
                   "figure shows; default: the one whose keypoints sit on the most salient patches")
    p.add_argument("--census", action="store_true", help="instead of clustering: where the keypoints of --out's "
                   "references land (segmentation), over expert episodes and --census-policy's unseen-object rollouts")
    p.add_argument("--census-policy", type=Path, help="a DVK policy.pt rolled out on --census-objects")
    p.add_argument("--census-objects", nargs="+", default=["Mug A", "Hammer", "Spatula"], help="unseen objects")
    p.add_argument("--census-rollouts", type=int, default=4, help="rollouts (even yaws) per object")
    p.add_argument("--results", type=Path, default=Path("results"), help="where --census writes keypoint_census.*")
    p.add_argument("--oracle-references", type=Path, help="with --census: tally all M candidate clusters of --out on "
                   "the expert's episodes and write this file: --out with the m candidates whose keypoints land on the "
                   "object most often (segmentation: an oracle no image policy has, a diagnostic, not the paper's vote)")
    return p.parse_args()


def load_features(name: str, folder: str, features_dir: Path, preset: str) -> dict:
    """One object's stage-02 file, checked: shapes, dtypes, finite values."""
    path = features_dir / f"{folder}.npz"
    rerun = C.command("02_extract_features.py", preset, [name], out=features_dir)
    f = C.load_npz(path, rerun, require=("keys", "saliency", "frames", "episode_starts", *FEATURE_FIELDS))
    keys, sal, N = f["keys"], f["saliency"], int(f["grid"])
    T = len(keys) if keys.ndim else 0
    held = len(C.held_frames(f)) if int(f.get("first_frames", 0)) else int(f["frames"])   # 02 --first-frames N: E x N
    if keys.ndim != 4 or keys.shape[1:3] != (N, N) or sal.shape != (T, N, N) or T != held or T == 0:
        raise C.DVKError(f"{path}: keys {keys.shape} / saliency {sal.shape} are not T x {N} x {N} x D / "
                         f"T x {N} x {N} with T = {held}; re-extract it: {rerun} --force")
    if keys.dtype.kind != "f" or sal.dtype.kind != "f":
        raise C.DVKError(f"{path}: keys {keys.dtype} / saliency {sal.dtype} should be floats; "
                         f"re-extract it: {rerun} --force")
    if not (np.isfinite(keys).all() and np.isfinite(sal).all()):
        raise C.DVKError(f"{path} contains NaN/inf features; re-extract it: {rerun} --force --dtype fp32")
    f["path"] = path
    return f


def check_same_extraction(feats: list[dict]) -> tuple[str, int, int]:
    """All objects' features must come from one backbone, grid and ViT input size."""
    made = [tuple(f[k].item() for k in FEATURE_FIELDS) for f in feats]
    for f, mk in zip(feats, made):
        if mk != made[0]:
            show = lambda m: f"{m[0]}, {m[1]} x {m[1]} grid, {m[2]} px"  # noqa: E731
            raise C.DVKError(f"{f['path']} was made with {show(mk)} but {feats[0]['path']} with {show(made[0])}; "
                             f"re-extract all with the same --backbone/--image-size and --force")
    return str(made[0][0]), int(made[0][1]), int(made[0][2])


def bag_of_features(feats: list[dict], every: int, first_frames: int | None = None):
    """Every k-th frame of each object (or the first_frames of each episode): keys (J*N*N) x 384
    float16, saliency J x N*N float32."""
    for f in feats:
        if int(f.get("first_frames", 0)) and not first_frames:
            raise C.DVKError(f"{f.get('path', 'features')} holds only each episode's first {int(f['first_frames'])} frames "
                             f"(02 --first-frames); cluster them with --first-frames N (N <= {int(f['first_frames'])})")
    rows = [C.feature_rows(f, C.first_frame_rows(f["episode_starts"], first_frames), f.get("path", "features"))
            if first_frames else slice(None, None, every) for f in feats]
    keys = np.concatenate([f["keys"][r] for f, r in zip(feats, rows)])        # J x N x N x 384
    sal = np.concatenate([f["saliency"][r] for f, r in zip(feats, rows)])     # J x N x N
    J = len(keys)
    return torch.from_numpy(keys.reshape(-1, keys.shape[-1])), torch.from_numpy(sal.reshape(J, -1).astype(np.float32))


def cluster(x: torch.Tensor, M: int, iters: int, seed: int, J: int, N: int):
    """Spherical K-Means of the bag into M candidates (paper Sec. IV, step 3); no cluster may be empty."""
    if M > len(x):
        raise C.DVKError(f"--M {M} clusters but the bag holds only {len(x)} vectors ({J} frames x {N} x {N} "
                         f"patches); lower --M or --every")
    t0 = time.perf_counter()
    res = C.kmeans(x, M, iters=iters, seed=seed, bar=True)
    seconds = time.perf_counter() - t0
    sizes = torch.bincount(res.labels, minlength=M)                           # M
    empty = (sizes == 0).nonzero().flatten().tolist()
    if empty:
        raise C.DVKError(f"K-Means left {len(empty)} of M={M} clusters empty (ids {empty[:8]}"
                         f"{'...' if len(empty) > 8 else ''}): the {len(x)} vectors hold fewer distinct features "
                         f"than M; lower --M or use more frames (--every 1)")
    return res, sizes, seconds


def first_episode_frames(f: dict) -> np.ndarray:
    """The demo frames of the object's first episode that its features hold (all, or its first N)."""
    held = C.held_frames(f)
    return held[held < f["episode_starts"][1]]


def figure_frames(f: dict, n: int) -> np.ndarray:
    """n frame indices spread over the object's first episode (approach, grasp, lift; with 02
    --first-frames its first N frames only)."""
    held = first_episode_frames(f)
    return held[np.linspace(0, len(held) - 1, n).round().astype(int)]


def demo_images(name: str, folder: str, demos_dir: Path, f: dict, preset: str) -> np.ndarray:
    """The object's demo frames (T x S x S x 3) that its features were made from (checked)."""
    path = C.demo_path(demos_dir, folder)
    demo = C.load_demos(demos_dir, name, preset)                              # npz or robomimic HDF5
    if len(demo["images"]) != int(f["frames"]):
        raise C.DVKError(f"{f['path']} was made from {int(f['frames'])} frames but {path} has "
                         f"{len(demo['images'])}; re-extract it: "
                         f"{C.command('02_extract_features.py', preset, [name], out=f['path'].parent, force=True)}")
    return demo["images"]                                                     # T x S x S x 3


def draw_keypoints(names, folders, feats, refs, images_of, n_frames, path):
    """Paper Fig. 3: coloured dots at each reference's keypoint (one colour per f_k) on demo frames."""
    import matplotlib.pyplot as plt

    m = len(refs)
    colours = plt.cm.hsv(np.linspace(0, 1, m, endpoint=False))               # m x 4
    fig, axes = plt.subplots(len(names), n_frames, figsize=(2.6 * n_frames, 2.7 * len(names)), squeeze=False)
    for r, (name, folder, f) in enumerate(zip(names, folders, feats)):
        images, idx = images_of[folder], figure_frames(f, n_frames)
        kp = C.keypoints_from_keys(f["keys"][C.feature_rows(f, idx)], refs).numpy()   # n x m x 2 in [-1, 1]
        for c, (t, xy) in enumerate(zip(idx, kp)):
            S = images.shape[1]
            ax = axes[r, c]
            ax.imshow(images[t], extent=(0, S, S, 0))
            px = (xy + 1) / 2 * S                                             # m x 2 pixel coords
            ax.scatter(px[:, 0], px[:, 1], s=22, c=colours, edgecolors="black", linewidths=0.5)
            ax.set_title(f"{C.display_name(folder)}, frame {t}", fontsize=8)
            ax.axis("off")
    fig.suptitle(f"DVK keypoints: the patch closest to each of m={m} references", fontsize=9)
    C.save_figure_atomic(fig, path)
    plt.close(fig)


def approach_frame(f: dict) -> int:
    """A frame 30% into the first episode: the gripper above the object, the object unoccluded
    (with 02 --first-frames: 30% into the frames held)."""
    held = first_episode_frames(f)
    return int(held[int(round(0.3 * len(held)))])


def most_salient_reference(feats, refs) -> int:
    """Rank of the reference whose keypoints, over the objects' approach frames, sit on the patches
    of highest saliency (on this task: a part of the object or the gripper, not the background)."""
    score = torch.zeros(len(refs))
    for f in feats:
        t = int(C.feature_rows(f, [approach_frame(f)])[0])                   # its row
        kp = C.keypoints_from_keys(f["keys"][t:t + 1], refs)[0]              # m x 2 in [-1, 1]
        N = f["saliency"].shape[-1]
        col, row = ((kp + 1) / 2 * N - 0.5).round().long().clamp(0, N - 1).unbind(-1)
        score += torch.from_numpy(f["saliency"][t].astype(np.float32))[row, col]  # m
    return int(score.argmax())


def draw_similarity(names, folders, feats, ref, ref_rank, images_of, path):
    """Paper Fig. 1: cosine similarity of one reference feature to every patch of each object's frame."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(3.0 * len(names), 3.2), squeeze=False)
    r = torch.nn.functional.normalize(torch.as_tensor(ref).float(), dim=0)   # 384
    frames = [approach_frame(f) for f in feats]
    sims = [(torch.nn.functional.normalize(torch.from_numpy(f["keys"][C.feature_rows(f, [t])[0]]).float(), dim=-1)
             @ r).numpy() for f, t in zip(feats, frames)]                     # each N x N cosine
    lo, hi = min(s.min() for s in sims), max(s.max() for s in sims)          # one colour scale for all
    for ax, name, folder, f, t, sim in zip(axes[0], names, folders, feats, frames, sims):
        images = images_of[folder]
        S, N = images.shape[1], sim.shape[0]
        ax.imshow(images[t], extent=(0, S, S, 0))
        im = ax.imshow(sim, extent=(0, S, S, 0), cmap="jet", alpha=0.5, vmin=lo, vmax=hi, interpolation="bicubic")
        row, col = np.unravel_index(sim.argmax(), sim.shape)
        ax.scatter([(col + 0.5) * S / N], [(row + 0.5) * S / N], s=40, c="red", edgecolors="white")
        ax.set_title(f"{C.display_name(folder)}, frame {t}\nmax cos {sim.max():.2f}", fontsize=8)
        ax.axis("off")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="cosine similarity")
    fig.suptitle(f"similarity to reference f_{ref_rank} (red: its keypoint)", fontsize=9)
    C.save_figure_atomic(fig, path)
    plt.close(fig)


def main():
    # 1. settings
    args = parse_args()
    C.set_matmul_dtype(args.matmul_dtype)
    intra = args.benchmark == "intra"
    fold = C.intra_fold(args.fold) if intra else None
    names = args.objects or (fold["train"] if intra else C.PRESETS[args.preset]["objects"])
    names = [C.canonical_name(n) for n in names]
    args.out = args.out or C.default_references(args.benchmark, args.fold, args.features)
    folders = [C.known_folder(n) for n in names]
    every = args.every or C.PRESETS[args.preset]["cluster_every"]
    if every < 1 or (args.first_frames is not None and args.first_frames < 1) or not 1 <= args.m <= args.M or not 0 <= (args.heatmap_ref or 0) < args.m:
        raise C.DVKError(f"need --every >= 1, --first-frames >= 1, 1 <= m <= M and 0 <= --heatmap-ref < m; got every={every}, "
                         f"first-frames={args.first_frames}, M={args.M}, m={args.m}, heatmap-ref={args.heatmap_ref}")
    if args.census:
        C.keypoint_census(args, names)
        return

    # 2. the training objects' features, all from one extraction, and the figures' demo frames
    #    (all checked here, before any work: a bad input is one line and nothing is written)
    feats = [load_features(n, f, args.features, args.preset) for n, f in zip(names, folders)]
    backbone, N, image_size = check_same_extraction(feats)
    h_names = [C.canonical_name(n) for n in args.heatmap_objects or names]
    h_folders = [C.known_folder(n) for n in h_names]
    h_feats = [load_features(n, f, args.features, args.preset) for n, f in zip(h_names, h_folders)]
    check_same_extraction(feats + h_feats)
    images_of = {f_: demo_images(n, f_, args.demos, ft, args.preset)
                 for n, f_, ft in zip(names + h_names, folders + h_folders, feats + h_feats)}
    C.ensure_writable_dir(args.out.parent)
    figures = C.ensure_writable_dir(args.figures or args.out.parent / ("figures" + (f"_intra{args.fold}" if intra else "")))

    # 3. K-Means on the bag of features (paper Sec. IV, steps 1-3)
    x, sal = bag_of_features(feats, every, args.first_frames)  # (J*N*N) x 384 f16, J x N*N
    J = len(sal)
    res, sizes, seconds = cluster(x, args.M, args.iters, args.seed, J, N)
    bag = f"the first {args.first_frames} of each episode" if args.first_frames else f"every {every}"
    print(f"K-Means: {len(x)} vectors x {x.shape[1]} ({J} frames, {bag}), M={args.M}: "
          f"{res.iterations} iterations in {seconds:.1f} s, inertia {res.inertia:.1f}")

    # 4. saliency vote: keep the m most voted clusters (Amir et al.; paper Sec. IV)
    kept, votes = C.saliency_vote(res.labels.view(J, N * N), sal, args.M, args.tau, args.m)  # m, M
    refs = res.centroids[kept]                                # m x 384 unit-norm references F
    print(f"vote (tau={args.tau}): kept m={args.m} of M={args.M} clusters with {int(votes[kept[0]])}..."
          f"{int(votes[kept[-1]])} votes of {J} images; {int((votes > 0).sum())} clusters got any vote")

    # 5. references.npz, atomically
    C.save_npz_atomic(args.out, reference_features=refs.numpy().astype(np.float32), kept=kept.numpy(),
                      votes=votes.numpy(), centroids=res.centroids.numpy(), cluster_sizes=sizes.numpy(),
                      M=np.int64(args.M), m=np.int64(args.m), tau=np.float64(args.tau),
                      backbone=np.str_(backbone), grid=np.int64(N), image_size=np.int64(image_size),
                      objects=np.array(folders), frames=np.int64(J), every=np.int64(every),
                      first_frames=np.int64(args.first_frames or 0),
                      inertia=np.float64(res.inertia), kmeans_seconds=np.float64(seconds), seed=np.int64(args.seed),
                      matmul_dtype=np.str_(C.matmul_dtype_name()))
    print(f"wrote {args.out}")

    # 6. figures: keypoints on demo frames (Fig. 3), one reference's similarity across objects (Fig. 1)
    draw_keypoints(names, folders, feats, refs, images_of, args.figure_frames, figures / "keypoints.png")
    k = most_salient_reference(h_feats, refs) if args.heatmap_ref is None else args.heatmap_ref
    draw_similarity(h_names, h_folders, h_feats, refs[k], k, images_of, figures / "similarity.png")
    print(f"wrote {figures / 'keypoints.png'} and {figures / 'similarity.png'}")


if __name__ == "__main__":
    C.run_main(main)
