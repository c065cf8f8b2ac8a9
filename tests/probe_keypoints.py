"""How much of the object's pose the DVK keypoints carry: a small MLP fitted from K(I) to the
object's yaw (sin, cos) and xy on the first 10 frames of 4 in 5 episodes (the arm still far away),
tested on the other episodes' frames. Also counts the keypoints that move across episodes at all.

    python tests/probe_keypoints.py --features features --demos demos --references features/references.npz
    python tests/probe_keypoints.py --demos demos --references features/references.npz --vit-image-size 448
    python tests/probe_keypoints.py --features features --demos demos --references features/references.npz --grasp

--grasp also probes the grasp point, where each demo's hand closed (a target from the demos alone).
--recluster also probes with references clustered from the probed frames themselves (at that grid).
--vit-image-size computes the keys of the probed frames here (the same ViT and dtype as stage 02,
at that input side: 448 px gives a 32 x 32 grid) instead of reading stage 02's, to measure what a
finer grid would give before paying for a full stage 02 at it.

A diagnosis tool, not a test: what state-mlp is given exactly, DVK-MLP must read from these numbers.
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


FRAMES = 10   # the first frames of each episode: the arm still far from the object


def probed_frames(starts, frames=FRAMES, offset=0):
    """frames offset .. offset + frames - 1 of each episode (clipped to its last frame)."""
    return np.concatenate([np.minimum(np.arange(s + offset, s + offset + frames), e - 1) for s, e in zip(starts[:-1], starts[1:])])


def held_out(starts, frames=FRAMES):
    """Per probed frame: whether its episode is one of the 1 in 5 the probe is tested on."""
    return np.repeat(np.arange(len(starts) - 1), frames) % 5 == 0


class PoseProbe:
    """A small MLP fitted from keypoints K(I) (E x 2m) to the object's pose (sin yaw, cos yaw, x, y:
    E x 4; or any E x d target, e.g. the grasp point) and, given labels (E ints, which of n_classes
    objects), also to which object it is. Inputs and targets standardized on the fitted rows; Adam
    1e-3, batches of 64."""

    def __init__(self, kp, pose, labels=None, n_classes=0, steps=3000, hidden=256):
        self.xm, self.xs, self.ym, self.ys = kp.mean(0), kp.std(0) + 1e-6, pose.mean(0), pose.std(0)
        X = torch.tensor((kp - self.xm) / self.xs, dtype=torch.float32)
        Y = torch.tensor((pose - self.ym) / self.ys, dtype=torch.float32)
        L = None if labels is None else torch.as_tensor(labels, dtype=torch.long)
        self.d = d = Y.shape[1]
        self.net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, d + n_classes))
        opt = torch.optim.Adam(self.net.parameters(), 1e-3)
        for _ in range(steps):
            b = torch.randint(len(X), (64,))
            out = self.net(X[b])                                                     # 64 x (d + n_classes)
            loss = ((out[:, :d] - Y[b]) ** 2).mean()
            if n_classes:
                loss = loss + torch.nn.functional.cross_entropy(out[:, d:], L[b])
            opt.zero_grad(), loss.backward(), opt.step()

    @torch.no_grad()
    def __call__(self, kp):
        """E x 2m keypoints -> (E x d target as fitted, e.g. sin, cos, x, y; E class indices, or None)."""
        out = self.net(torch.tensor((np.asarray(kp) - self.xm) / self.xs, dtype=torch.float32)).numpy()
        return out[:, :self.d] * self.ys + self.ym, (out[:, self.d:].argmax(1) if out.shape[1] > self.d else None)


def yaw_error_deg(p, y):
    """|yaw(p) - yaw(y)| in degrees, wrapped to [0, 180], rows of (sin, cos, ...)."""
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(p[:, 0], p[:, 1]) - np.arctan2(y[:, 0], y[:, 1]))))))


def grasp_points(actions, proprio, starts) -> np.ndarray:
    """E x 3: where each demo's hand closed, the eef position at its first close command (grip > 0.5;
    the last frame if it never closes). A target any demonstration carries, without the simulator."""
    out = []
    for s, e in zip(starts[:-1], starts[1:]):
        close = np.flatnonzero(np.asarray(actions[s:e, 3]) > 0.5)
        out.append(np.asarray(proprio[s + (close[0] if len(close) else e - s - 1), :3], np.float64))
    return np.array(out)


def probe_grasp(keys, demo, refs, frames=FRAMES, steps=3000):
    """As probe(), with the demo's grasp point (grasp_points) as the target: (xyz error mm of the held-out
    frames, the error of predicting the fitted mean)."""
    starts = demo["episode_starts"]
    idx = probed_frames(starts, frames)
    probed = keys if len(keys) == len(idx) else keys[idx]
    kp = C.keypoints_from_keys(probed, refs).flatten(1).numpy()                     # E*frames x 2m
    y = np.repeat(grasp_points(demo["actions"], demo["proprio"], starts), frames, axis=0)   # E*frames x 3
    test = held_out(starts, frames)
    net = PoseProbe(kp[~test], y[~test], steps=steps)
    p, _ = net(kp[test])
    return 1000 * np.linalg.norm(p - y[test], axis=1), 1000 * np.linalg.norm(y[test] - net.ym, axis=1)


def probe(keys, pose, starts, refs, folder, frames=FRAMES, steps=3000, subpatch=False, offset=0):
    """keys: T x N x N x D of every frame, or of probed_frames(starts) only (then len(keys) is E * frames)."""
    idx = probed_frames(starts, frames, offset)
    probed = keys if len(keys) == len(idx) else keys[idx]                           # E*frames x N x N x D
    kp = C.keypoints_from_keys(probed, refs, subpatch=subpatch).flatten(1).numpy()   # E*frames x 2m
    y = C.object_state(pose[idx], folder, [folder])[:, :4].numpy()                 # sin, cos, x, y
    test = held_out(starts, frames)
    train = ~test
    net = PoseProbe(kp[train], y[train], steps=steps)
    p, _ = net(kp[test])
    yaw_err = yaw_error_deg(p, y[test])
    xy_err = 1000 * np.linalg.norm(p[:, 2:] - y[test, 2:], axis=1)
    xy_mean_err = 1000 * np.linalg.norm(y[test, 2:] - net.ym[2:], axis=1)
    first = C.keypoints_from_keys(probed[::frames], refs, subpatch=subpatch).numpy()    # E x m x 2, frame `offset`
    moving = int((first.std(0).max(1) > 0.05).sum())
    return yaw_err, xy_err, xy_mean_err, moving, first.shape[1]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", type=Path, default=Path("features"), help="stage 02's <folder>.npz")
    p.add_argument("--demos", type=Path, default=Path("demos"), help="stage 01's <folder>.npz (object_pose)")
    p.add_argument("--references", type=Path, default=Path("features/references.npz"), help="stage 03's references")
    p.add_argument("--objects", nargs="+", default=C.INTER_TRAIN, help="objects to probe")
    p.add_argument("--subpatch", action="store_true", help="the keypoints of encoder dvk_sub (between patch centres)")
    p.add_argument("--vit-image-size", type=int, help="compute the probed frames' keys here at this ViT input side "
                   "(e.g. 448: a 32 x 32 grid) instead of reading --features")
    p.add_argument("--dtype", choices=sorted(C.MATMUL_DTYPES), default=C.MATMUL_DTYPE_DEFAULT,
                   help="with --vit-image-size: the ViT's compute dtype (stage 02's default)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--offset", type=int, nargs="+", default=[0], help="probe frames OFFSET .. OFFSET + 9 of each episode "
                   "(several: one probe each; 0 = the arm far away, ~50 = the hand at the object)")
    p.add_argument("--grasp", action="store_true", help="also probe the grasp point: where each demo's hand "
                   "closed (eef xyz at its first close command), a target from the demonstration alone")
    p.add_argument("--recluster", action="store_true", help="also probe with references clustered here (stage 03's "
                   "K-Means + vote, M, m, tau of the paper) from the probed frames' own keys and saliency, training episodes only")
    args = p.parse_args()
    torch.manual_seed(0), torch.set_num_threads(args.threads)
    if args.vit_image_size and args.offset != [0]:
        raise C.DVKError("--vit-image-size probes the first frames only; leave out --offset")
    refs = C.load_npz(args.references, "03_cluster_references.py", require=("reference_features",))["reference_features"]
    if args.vit_image_size:
        model, _ = C.load_vit("dinov2_vits14_imgfocus", dtype=C.MATMUL_DTYPES[args.dtype])
    probed = {}                                   # name -> (demo, keys, saliency)
    for name in args.objects:
        folder = C.folder_name(name)
        demo = C.load_demos(args.demos, name)
        if args.vit_image_size:
            frames = probed_frames(demo["episode_starts"])
            keys, sal = C.extract_features(model, demo["images"][frames], args.vit_image_size)   # E*10 x N x N x 384
            print(f"{name:>12s}: keys of {len(frames)} frames at {args.vit_image_size} px ({keys.shape[1]} x {keys.shape[2]} grid)", flush=True)
        else:
            f = C.load_npz(args.features / f"{folder}.npz", "02_extract_features.py", require=("keys", "saliency"))
            keys, sal = f["keys"], f["saliency"]
            C.feature_rows(f, np.arange(int(f["episode_starts"][-1])))    # every frame (not 02 --first-frames)
        probed[name] = demo, keys, sal
    for name, (demo, keys, _) in probed.items() if args.grasp else ():
        err, mean_err = probe_grasp(keys, demo, refs)
        print(f"{name:>12s} grasp point: error median {np.median(err):.1f} mm (90th percentile {np.percentile(err, 90):.1f}; "
              f"the training mean: {np.median(mean_err):.1f} mm)", flush=True)
    reference_sets = {"": refs}
    if args.recluster:
        reference_sets[", re-clustered"] = recluster(probed)
    for label, R in reference_sets.items():
        for name, (demo, keys, _) in probed.items():
            for offset in args.offset:
                yaw_err, xy_err, xy_mean_err, moving, m = probe(keys, demo["object_pose"], demo["episode_starts"], R,
                                                               C.folder_name(name), subpatch=args.subpatch, offset=offset)
                at = f" frames {offset}-{offset + FRAMES - 1}" if args.offset != [0] else ""
                print(f"{name:>12s}{at}{label}: yaw error median {np.median(yaw_err):.1f} deg (90th percentile {np.percentile(yaw_err, 90):.1f}); "
                      f"xy error median {np.median(xy_err):.1f} mm (the training mean: {np.median(xy_mean_err):.1f} mm); "
                      f"{moving} of {m} keypoints move across episodes at frame {offset}", flush=True)


def recluster(probed, M=C.M_CANDIDATES, m=C.M_KEEP, tau=C.TAU):
    """Stage 03 on the probed frames (the first FRAMES of each training episode, every object): K-Means
    of their keys into M, the saliency vote keeps m (paper Sec. IV). Returns m x 384 references."""
    keys, sal = [], []
    for demo, k, s in probed.values():
        rows = probed_frames(demo["episode_starts"])
        if len(k) != len(rows):                                          # stage 02's keys of every frame
            k, s = k[rows], s[rows]
        train = ~held_out(demo["episode_starts"])
        keys.append(k[train].reshape(-1, k.shape[-1])), sal.append(s[train].reshape(int(train.sum()), -1))
    x, saliency = np.concatenate(keys), torch.from_numpy(np.concatenate(sal).astype(np.float32))   # (J*P) x 384, J x P
    res = C.kmeans(torch.from_numpy(x), M, seed=0)
    kept, votes = C.saliency_vote(res.labels.view(len(saliency), -1), saliency, M, tau, m)
    print(f"re-clustered: K-Means of {len(x)} keys ({len(saliency)} frames) into M={M}, kept m={m} "
          f"with {int(votes[kept[0]])}..{int(votes[kept[-1]])} votes", flush=True)
    return res.centroids[kept]


if __name__ == "__main__":
    C.run_main(main)
