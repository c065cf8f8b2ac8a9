"""How much of the object's pose the DVK keypoints carry: a small MLP fitted from K(I) to the
object's yaw (sin, cos) and xy on the first 10 frames of 4 in 5 episodes (the arm still far away),
tested on the other episodes' frames. Also counts the keypoints that move across episodes at all.

    python tests/probe_keypoints.py --features features --demos demos --references features/references.npz

A diagnosis tool, not a test: what state-mlp is given exactly, DVK-MLP must read from these numbers.
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def probe(keys, pose, starts, refs, folder, frames=10, steps=3000, subpatch=False):
    idx = np.concatenate([np.arange(s, s + frames) for s in starts[:-1]])
    episode = np.repeat(np.arange(len(starts) - 1), frames)
    kp = C.keypoints_from_keys(keys[idx], refs, subpatch=subpatch).flatten(1).numpy()   # N x 2m
    y = C.object_state(pose[idx], folder, [folder])[:, :4].numpy()                 # sin, cos, x, y
    train, test = episode % 5 != 0, episode % 5 == 0
    xm, xs, ym, ys = kp[train].mean(0), kp[train].std(0) + 1e-6, y[train].mean(0), y[train].std(0)
    X, Y = torch.tensor((kp - xm) / xs, dtype=torch.float32), torch.tensor((y - ym) / ys, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 4))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    Xt, Yt = X[train], Y[train]
    for _ in range(steps):
        b = torch.randint(len(Xt), (64,))
        loss = ((net(Xt[b]) - Yt[b]) ** 2).mean()
        opt.zero_grad(), loss.backward(), opt.step()
    with torch.no_grad():
        p = net(X[test]).numpy() * ys + ym
    yaw_err = np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(p[:, 0], p[:, 1]) - np.arctan2(y[test, 0], y[test, 1]))))))
    xy_err = 1000 * np.linalg.norm(p[:, 2:] - y[test, 2:], axis=1)
    xy_mean_err = 1000 * np.linalg.norm(y[test, 2:] - ym[2:], axis=1)
    first = C.keypoints_from_keys(keys[starts[:-1]], refs, subpatch=subpatch).numpy()   # E x m x 2, frame 0
    moving = int((first.std(0).max(1) > 0.05).sum())
    return yaw_err, xy_err, xy_mean_err, moving, first.shape[1]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", type=Path, default=Path("features"), help="stage 02's <folder>.npz")
    p.add_argument("--demos", type=Path, default=Path("demos"), help="stage 01's <folder>.npz (object_pose)")
    p.add_argument("--references", type=Path, default=Path("features/references.npz"), help="stage 03's references")
    p.add_argument("--objects", nargs="+", default=C.INTER_TRAIN, help="objects to probe")
    p.add_argument("--subpatch", action="store_true", help="the keypoints of encoder dvk_sub (between patch centres)")
    args = p.parse_args()
    torch.manual_seed(0), torch.set_num_threads(1)
    refs = C.load_npz(args.references, "03_cluster_references.py", require=("reference_features",))["reference_features"]
    for name in args.objects:
        folder = C.folder_name(name)
        feat = C.load_npz(args.features / f"{folder}.npz", "02_extract_features.py", require=("keys",))
        demo = C.load_demos(args.demos, name)
        yaw_err, xy_err, xy_mean_err, moving, m = probe(feat["keys"], demo["object_pose"], demo["episode_starts"], refs, folder,
                                                       subpatch=args.subpatch)
        print(f"{name:>12s}: yaw error median {np.median(yaw_err):.1f} deg (90th percentile {np.percentile(yaw_err, 90):.1f}); "
              f"xy error median {np.median(xy_err):.1f} mm (the training mean: {np.median(xy_mean_err):.1f} mm); "
              f"{moving} of {m} keypoints move across episodes at frame 0")


if __name__ == "__main__":
    C.run_main(main)
