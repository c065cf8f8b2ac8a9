"""Stage 04 - behaviour cloning on DVK keypoints (paper Sec. IV "Policy Learning", Sec. V "Evaluation").

The state of the policy is the keypoint vector K(I) of the camera image (for each of the m
reference features f_k, the grid coordinate of the most similar patch, 2m numbers in [-1, 1])
plus the proprioception s (eef position, quaternion, gripper; 9 numbers). K(I) is computed from
stage 02's saved 'key' features and stage 03's references: the ViT is never run on the demos
again. An MLP pi(s, K(I)) is fitted to the expert actions with the BC loss (paper eq. 3)

    argmin_theta  E_(I, s, a) ~ D_E  || pi(s, K(I)) - a ||^2

with Adam. As in the paper (after robomimic) the policy is rolled out in the training
environments every `eval_every` epochs and the checkpoint with the best success is kept (ties:
the later one). Presets (an epoch = `steps` gradient steps, robomimic's convention):
    paper  600 epochs x 500 steps, batch 16, lr 1e-4, MLP 1024-1024, rollouts every 20 epochs:
           10 per training object (yaws evenly over 360 deg), horizon 200
    cpu    100 epochs x 100 steps, batch 64, lr 1e-3, MLP 1024-1024, every 20 epochs:
           3 rollouts per training object, horizon 200
    tiny   20 epochs x 25 steps, batch 64, lr 1e-3, MLP 256-256, one check after the last epoch:
           1 rollout per training object, horizon 30 (a smoke test of the mechanics: nothing lifts
           in 30 steps, so the selection is trivial)

    python 04_train_bc.py --preset tiny                                    # after 01..03 --preset tiny
    python 04_train_bc.py --preset cpu --benchmark inter                   # Mug D, Pan, Screwdriver
    python 04_train_bc.py --preset paper --benchmark intra --fold 0 --references features/refs_intra0.npz
    python 04_train_bc.py --preset cpu --seed 1 --eval-rollouts 0          # no rollouts: last epoch kept

Writes runs/<name>/policy.pt (weights, input normalisation, references, backbone, ViT input size,
camera image size, config; see common.save_policy) and runs/<name>/train_log.jsonl (one line
per epoch: loss; and success where rolled out). <name> defaults to <benchmark>[<fold>]_s<seed>.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

import common as C

TRAIN = {  # paper Sec. V "Evaluation" (600 epochs, roll out every 20) and robomimic's BC defaults
    "paper": dict(epochs=600, steps=500, batch=16, lr=1e-4, hidden=(1024, 1024), eval_every=20, eval_rollouts=10,
                  horizon=C.HORIZON),
    "cpu": dict(epochs=100, steps=100, batch=64, lr=1e-3, hidden=(1024, 1024), eval_every=20, eval_rollouts=3,
                horizon=C.HORIZON),
    "tiny": dict(epochs=20, steps=25, batch=64, lr=1e-3, hidden=(256, 256), eval_every=20, eval_rollouts=1,
                 horizon=30),
}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(TRAIN), default="cpu", help="named size of the run (see above)")
    p.add_argument("--benchmark", choices=["inter", "intra"], default="inter", help="which split's training objects")
    p.add_argument("--fold", type=int, default=0, help="intra only: fold 0..3 (test mug A..D left out)")
    p.add_argument("--objects", nargs="+", help="training objects; default: the split's (tiny: the tiny preset's)")
    p.add_argument("--demos", type=Path, default=Path("demos"), help="stage 01's <folder>.npz (proprio, actions)")
    p.add_argument("--features", type=Path, default=Path("features"), help="stage 02's <folder>.npz (keys)")
    p.add_argument("--references", type=Path, default=Path("features/references.npz"), help="stage 03's references")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="parent folder of runs/<name>/")
    p.add_argument("--name", help="run name; default <benchmark>[<fold>]_s<seed>")
    p.add_argument("--encoder", choices=sorted(C.ENCODERS), default="dvk", help="visual state (dvk: keypoints K(I))")
    p.add_argument("--head", choices=sorted(C.HEADS), default="mlp", help="policy head")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--eval-every", type=int, help="override: roll out every k epochs")
    p.add_argument("--eval-rollouts", type=int, help="override: rollouts per training object per check (0: none)")
    p.add_argument("--envs", type=int, default=4, help="environments stepped in lockstep per object during checks")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads; 1 is fastest when other jobs share "
                   "the cores (measured: a busy core stalls every parallel op, batch-4 ViT 69 ms vs 515 ms)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, minibatches and rollouts")
    return p.parse_args()


def training_objects(args) -> list[str]:
    if args.objects:
        return args.objects
    if args.benchmark == "intra":
        if not 0 <= args.fold < len(C.INTRA_FOLDS):
            raise C.DVKError(f"--fold {args.fold}: the intra benchmark has folds 0..{len(C.INTRA_FOLDS) - 1}")
        return C.INTRA_FOLDS[args.fold]["train"]
    return C.PRESETS["tiny"]["objects"] if args.preset == "tiny" else C.INTER_TRAIN


def load_references(path: Path) -> dict:
    refs = C.load_npz(path, "python 03_cluster_references.py")
    for k in ("reference_features", "backbone", "image_size", "grid"):
        if k not in refs:
            raise C.DVKError(f"{path} lacks '{k}'; rerun 03_cluster_references.py")
    return refs


def build_dataset(names, args, refs):
    """X: T x (2m + 9) keypoints + proprio, Y: T x 4 actions, over all training objects' demos."""
    X, Y, cam = [], [], set()
    for name in names:
        folder = C.folder_name(name)
        feat = C.load_npz(args.features / f"{folder}.npz", f'python 02_extract_features.py --objects "{name}"')
        made = (str(feat["backbone"]), int(feat["image_size"]), int(feat["grid"]))
        want = (str(refs["backbone"]), int(refs["image_size"]), int(refs["grid"]))
        if made != want:
            raise C.DVKError(f"{args.features / folder}.npz was extracted with {made[0]} at {made[1]} px "
                             f"({made[2]}x{made[2]} grid) but {args.references} was clustered from {want[0]} at "
                             f"{want[1]} px ({want[2]}x{want[2]}); re-extract or re-cluster so they agree")
        demo = C.load_npz(args.demos / f"{folder}.npz", f'python 01_collect_demos.py --objects "{name}"')
        if len(demo["actions"]) != len(feat["keys"]):
            raise C.DVKError(f"{folder}: {len(demo['actions'])} demo frames but {len(feat['keys'])} feature "
                             f"frames; rerun 02_extract_features.py --force")
        kp = C.ENCODERS[args.encoder].offline(feat, refs["reference_features"])    # T x m x 2
        X.append(C.policy_input(kp, demo["proprio"]))                              # T x (2m + 9)
        Y.append(torch.as_tensor(demo["actions"], dtype=torch.float32))            # T x 4
        cam.add(int(demo["image_size"]))
    if len(cam) != 1:
        raise C.DVKError(f"the demos were recorded at different camera sizes {sorted(cam)}; recollect them")
    return torch.cat(X), torch.cat(Y), cam.pop()


def rollout_check(model, encoder, envs_by_object, cfg, seed):
    """Success rate of the current weights in the training environments (yaws evenly over 360 deg,
    shifted by the seed so checks and the final evaluation do not share yaws)."""
    model.eval()
    policy, results = C.DVKPolicy(model, encoder), {}
    for name, envs in envs_by_object.items():
        yaws = [(y + 7.0 * seed) % 360 for y in C.even_yaws(cfg["eval_rollouts"])]
        rs = C.run_lockstep(envs, policy, yaws, cfg["horizon"])
        results[name] = float(np.mean([r.success for r in rs]))
    model.train()
    return float(np.mean(list(results.values()))), results


def main():
    # 1. settings and seeding
    args = parse_args()
    cfg = dict(TRAIN[args.preset])
    for k in ("epochs", "eval_every", "eval_rollouts"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    names = training_objects(args)
    name = args.name or (f"{args.benchmark}{args.fold if args.benchmark == 'intra' else ''}_s{args.seed}")
    run_dir = C.ensure_writable_dir(args.runs / name)
    C.seed_everything(args.seed)
    torch.set_num_threads(args.threads)

    # 2. dataset D_E: K(I) from the saved features (no ViT) + proprio -> actions
    refs = load_references(args.references)
    X, Y, camera_size = build_dataset(names, args, refs)                           # T x (2m+9), T x 4
    print(f"dataset: {len(X)} frames of {', '.join(names)}; input {X.shape[1]} = 2m + 9 "
          f"(m = {len(refs['reference_features'])}), camera {camera_size} px")

    # 3. policy pi(s, K(I)) with the input statistics inside, Adam
    model = C.HEADS[args.head](X.shape[1], Y.shape[1], cfg["hidden"])
    model.set_normalisation(X)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    meta = dict(head=args.head, encoder=args.encoder, hidden=list(cfg["hidden"]), in_dim=int(X.shape[1]),
                references=torch.as_tensor(refs["reference_features"]),
                references_digest=C.references_digest(refs["reference_features"]),
                backbone=str(refs["backbone"]), vit_image_size=int(refs["image_size"]), grid=int(refs["grid"]),
                camera_image_size=camera_size, train_objects=[C.folder_name(n) for n in names],
                benchmark=args.benchmark, fold=args.fold, seed=args.seed, preset=args.preset,
                config={k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()})

    # 4. environments + live encoder for the rollout checks (checkpoint selection, paper Sec. V)
    envs_by_object, encoder = {}, None
    if cfg["eval_rollouts"] > 0:
        encoder = C.DVKEncoder(meta["backbone"], refs["reference_features"], meta["vit_image_size"])
        n_env = max(1, min(args.envs, cfg["eval_rollouts"]))
        envs_by_object = {n: [C.make_env(n, camera_size, render=True, seed=args.seed + i) for i in range(n_env)]
                          for n in names}

    # 5. training loop: MSE (eq. 3); every eval_every epochs a rollout check, keep the best
    gen = torch.Generator().manual_seed(args.seed)
    log, best, t0 = [], None, time.time()
    bar = C.progress(range(1, cfg["epochs"] + 1), desc="epochs")
    for epoch in bar:
        losses = []
        for _ in range(cfg["steps"]):
            idx = torch.randint(len(X), (cfg["batch"],), generator=gen)
            loss = ((model(X[idx]) - Y[idx]) ** 2).sum(1).mean()                    # ||pi - a||^2
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        entry = dict(epoch=epoch, loss=float(np.mean(losses)), seconds=round(time.time() - t0, 2))
        check = envs_by_object and (epoch % cfg["eval_every"] == 0 or epoch == cfg["epochs"])
        if check:
            entry["success"], entry["success_per_object"] = rollout_check(model, encoder, envs_by_object, cfg, args.seed)
        last_unchecked = not envs_by_object and epoch == cfg["epochs"]           # no rollouts: keep the last
        # >=: on a tie the later, longer-trained checkpoint wins
        if last_unchecked or check and (best is None or entry["success"] >= best["success"]):
            best = entry
            C.save_policy(run_dir / "policy.pt", model, {**meta, "epoch": epoch, "selection": entry})
        log.append(entry)
        write_log(run_dir / "train_log.jsonl", log)
        bar.set_postfix(loss=f"{entry['loss']:.4f}", **({"success": entry["success"]} if check else {}))

    # 6. summary
    for envs in envs_by_object.values():
        for e in envs:
            e.close()
    print(f"loss {log[0]['loss']:.4f} (epoch 1) -> {log[-1]['loss']:.4f} (epoch {len(log)}), "
          f"{log[0]['loss'] / max(log[-1]['loss'], 1e-12):.1f}x lower, in {time.time() - t0:.0f} s; kept epoch "
          f"{best['epoch']} (success {best.get('success', 'not rolled out')}) -> {run_dir / 'policy.pt'}")


def write_log(path: Path, log: list) -> None:
    """train_log.jsonl, rewritten whole and renamed into place after every epoch."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(e) + "\n" for e in log))
    os.replace(tmp, path)


if __name__ == "__main__":
    C.run_main(main)
