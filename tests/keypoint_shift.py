"""How far a small shift of the object moves K(I_0): each of an object's first N demos rendered at its
first frame twice, at the demo's own placement and at the same yaw with the object at the centre
(as 05 places it; the demos' xy jitter is up to 1 cm), and the two keypoint vectors compared.

    python tests/keypoint_shift.py --features features60 --demos demos60 --policy runs60_first0/inter_dvk-mlp_s0/policy.pt --objects "Mug D" --n 10

Per demo: the xy shift (mm), how many of the m keypoints change patch, and the distance between the
two K(I_0) in the policy's own standardised input units (its in_std: what its first layer sees),
beside the distance from that demo's K(I_0) to the nearest *other* demo's (the training rows, from
stage 02's keys). Where a 1 cm shift moves K(I_0) farther than the demos lie from one another, the
keypoints do not tell a shifted placement from another demo's, and a policy fitted to the demos'
K(I_0) treats it as a new state. Also per reference, the margin between its best and second-best
patch similarity at the demos' first frames: a near-tie flips with any change of the image (the
ViT's attention is global, so the object's shift changes every patch's feature a little); and how
many keypoints already sit on another patch 1, 2, 4 and 8 steps into the same demos, the object not
yet touched (what 04 --first-frame-jitter trains on).

--soft T does the same for a soft keypoint instead of the paper's argmax: the similarity-weighted mean
patch position, softmax(similarity / T) over the patches (soft_keypoints), standardised by its own
spread over the demos' first frames: would a keypoint that moves continuously with the object
keep a shifted placement nearer its own demo?

A diagnosis tool, not a test: the ViT, grid and dtype of stage 02, fp32 or bf16 as it recorded.
"""
import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def vit_keys(vit, images):
    """Stage 02's 'key' features of B rendered frames (B x P x D), as the live encoder computes them."""
    return C.extract_features(vit.model, images, vit.image_size, batch_size=len(images), dtype=vit.dtype,
                              show_progress=False, pooled=False)[0]


def similarities(keys, references) -> torch.Tensor:
    """T x P x D keys (or T x N x N x D), m x D references -> T x P x m cosine similarities."""
    keys = torch.as_tensor(keys).float().flatten(1, -2)
    return F.normalize(keys, dim=-1) @ F.normalize(torch.as_tensor(references).float(), dim=-1).T


def top2_margin(keys, references) -> np.ndarray:
    """T x P x D keys, m x D references -> T x m: best minus second-best cosine similarity."""
    top = similarities(keys, references).topk(2, dim=1).values           # T x 2 x m
    return (top[:, 0] - top[:, 1]).numpy()


def soft_keypoints(keys, references, temperature: float) -> np.ndarray:
    """T x P x D keys, m x D references -> T x 2m: per reference the mean patch position (x, y in
    [-1, 1], common.patch_coords) under softmax(cosine similarity / temperature) over the patches."""
    w = torch.softmax(similarities(keys, references) / temperature, dim=1)    # T x P x m
    xy = C.patch_coords(torch.arange(w.shape[1]), math.isqrt(w.shape[1])).float()          # P x 2
    return torch.einsum("tpm,pc->tmc", w, xy).flatten(1).numpy()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", type=Path, required=True, help="stage 02's folder (keys; references.npz of stage 03)")
    p.add_argument("--demos", type=Path, required=True, help="stage 01's folder (yaw, xy of each demo)")
    p.add_argument("--policy", type=Path, required=True, help="a DVK policy.pt of 04 (its input standardisation)")
    p.add_argument("--objects", nargs="+", required=True, help="training objects to shift")
    p.add_argument("--n", type=int, default=10, help="first N demos of each object")
    p.add_argument("--soft", type=float, help="a soft keypoint at this softmax temperature (cosine units) instead of the argmax")
    args = p.parse_args()
    torch.set_num_threads(1)
    model, meta = C.load_policy(args.policy, "04_train_bc.py")
    if model.spec["encoder"] not in C.KEYPOINT_STATES:
        raise C.DVKError(f"{args.policy} is a {model.spec['encoder']} policy: pass a DVK (keypoint) policy.pt")
    refs = C.load_npz(args.features / "references.npz", "03_cluster_references.py", require=("reference_features",))["reference_features"]
    m, patch = len(refs), 2 / int(meta["grid"])
    std = model.in_std[:2 * m].numpy()                                   # 2m: the keypoints' part of the input
    small = std < patch
    print(f"{args.policy}: {int(small.sum())} of {2 * m} keypoint coordinates are standardised by a std below one "
          f"patch ({patch:.3f}; median of those {np.median(std[small]) if small.any() else float('nan'):.3f}, "
          f"of all {np.median(std):.3f}){'; --std-floor ' + str(model.spec['std_floor']) if model.spec.get('std_floor') else ''}")
    vits = {}                                                            # one ViT per stage-02 setting: loaded once
    for name in args.objects:
        folder = C.folder_name(name)
        f = C.load_npz(args.features / f"{folder}.npz", "02_extract_features.py", require=("keys", "episode_starts"))
        first = f["keys"][C.feature_rows(f, f["episode_starts"][:-1])]    # E x P x D: every demo's frame 0
        trained = (soft_keypoints(first, refs, args.soft) if args.soft else
                   C.keypoints_from_keys(first, refs).flatten(1).numpy())  # E x 2m
        if args.soft:                                                      # its own spread: no policy was trained on it
            std = trained.std(0) + 1e-6
        setting = (str(f["backbone"]), int(f["image_size"]), str(f["dtype"]))
        if setting not in vits:
            vits[setting] = C.ViTStateEncoder("dvk", setting[0], refs, setting[1], dtype=C.MATMUL_DTYPES[setting[2]])
        vit = vits[setting]
        demo = C.load_demos(args.demos, name)
        env = C.make_env(name, int(meta["camera_image_size"]), render=True, camera=C.recorded_camera(meta))
        rows = []
        for e, (yaw, xy) in enumerate(zip(demo["yaw"][:args.n], demo["xy"])):
            kp = []
            for place in (tuple(xy), (0.0, 0.0)):
                env.set_next_placement(float(yaw), place)
                image = C.image_from_obs(env.reset())[None]
                kp.append(soft_keypoints(vit_keys(vit, image), refs, args.soft)[0] if args.soft
                          else vit(image)[0].numpy()[0])                  # 2m
            own, centre = kp
            others = np.delete(trained, e, 0)
            rows.append((1000 * np.linalg.norm(xy), int((np.abs(own - centre).reshape(m, 2).max(1) > (0.5 if args.soft else 1e-6) * patch).sum()),
                         np.linalg.norm((own - centre) / std), np.linalg.norm((others - own) / std, axis=1).min(),
                         np.abs(own - trained[e]).max() / patch))
        env.close()
        margin = top2_margin(first, refs)                                 # E x m
        print(f"{name}: K(I_0) at the demo's own xy -> at the centre (same yaw), first {len(rows)} demos"
              + (f"; soft keypoints at T = {args.soft:g} ('change patch': move by more than half a patch)" if args.soft else ""))
        for r in rows:
            print(f"   shift {r[0]:4.1f} mm: {r[1]:2d} of {m} keypoints change patch; standardised distance {r[2]:5.1f} "
                  f"(to the nearest other demo: {r[3]:5.1f}); live vs stage 02 at its own xy: {r[4]:.2f} patch")
        a = np.array(rows)
        print(f"   median: {np.median(a[:, 1]):.0f} keypoints move, distance {np.median(a[:, 2]):.1f} against "
              f"{np.median(a[:, 3]):.1f} to the nearest other demo; the shifted K(I_0) is farther from its own demo than "
              f"that demo's nearest neighbour in {int((a[:, 2] > a[:, 3]).sum())} of {len(a)}")
        print(f"   references whose best patch leads the second by < 0.01 cosine at a demo's first frame: median "
              f"{np.median((margin < 0.01).sum(1)):.0f} of {m} (< 0.02: {np.median((margin < 0.02).sum(1)):.0f})")
        later = {j: C.keypoints_from_keys(f["keys"][C.feature_rows(f, f["episode_starts"][:args.n] + j)], refs).flatten(1).numpy()
                 for j in (1, 2, 4, 8)}                                   # the same demos j steps on (stage 02)
        flips = {j: np.median((np.abs(k - trained[:args.n]).reshape(len(k), m, 2).max(2) > 1e-6).sum(1))
                 for j, k in later.items()}
        print(f"   keypoints on another patch than at frame 0, the object not yet touched (median of the {args.n} "
              f"demos): " + ", ".join(f"{v:.0f} at step {j}" for j, v in flips.items()))


if __name__ == "__main__":
    C.run_main(main)
