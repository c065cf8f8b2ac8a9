"""Stage 04 - behaviour cloning on DVK keypoints and on the baselines' states (paper Sec. IV "Policy Learning", Sec. V).

The state of the DVK policy is the keypoint vector K(I) of the camera image (for each of the m
reference features f_k, the grid coordinate of the most similar patch, 2m numbers in [-1, 1])
plus the proprioception s (eef position, quaternion, gripper; 9 numbers). K(I) is computed from
stage 02's saved 'key' features and stage 03's references: the ViT is never run on the demos
again. An MLP pi(s, K(I)) is fitted to the expert actions with the BC loss (paper eq. 3)

    argmin_theta  E_(I, s, a) ~ D_E  || pi(s, K(I)) - a ||^2

with Adam. One training loop serves every method = --encoder x --head (common.BCPolicy):
    encoders  dvk (K(I)); dvk_sub (K(I) refined between patch centres, common.subpatch_offsets); cls, cls_gem (the same ViT's [CLS] / [CLS] ++ GeM-pooled patch tokens,
              paper Table III; saved by stage 02 too: no stage 03); scratch (robomimic: ResNet-18 + spatial
              softmax (32 keypoints) + linear 64, random 76/84 crops, trained on the demo images);
              sl, dino, r3m (frozen pretrained ResNet-50 + spatial softmax), mvp, vc1, soup (frozen
              MAE ViT-B/16 [CLS]) from local weight files (--weights; they cannot download here);
              state (state-mlp: the simulator's object yaw as sin/cos, its xy and a one-hot of the
              training object, from the demos' object_pose: no vision, the upper bound of BC here)
    heads     mlp (eq. 3) or rnn (robomimic BC-RNN: LSTM 2 layers -> 5-mode GMM, NLL on windows of 10)
    recipe    --grip ce (the grip as a 3-way open/hold/close decision), --chunk K (K actions per
              call, temporally ensembled in the loop) and --history K (the gripper joints' change
              over the last K - 1 steps: whether the fingers still close), --keypoint-swap P (DVK:
              a keypoint swapped for another frame's with probability P while training), --first-frame
              [only] (the episode's first frame's visual state beside the current one's, or in its place),
              --action-frame object (privileged states: the hand's motion in the object's frame); the defaults
              (--grip mse --chunk 1 --history 1) are the paper's MLP
As in the paper (after robomimic) the policy is rolled out in the training environments every
`eval_every` epochs and the checkpoint with the best success is kept (ties: the later one); the
checks use fixed yaws half a step off 05's, and their curve is saved (checks.json, checks.png).
Presets (an epoch = `steps` gradient steps, robomimic's convention):
    paper  600 epochs x 500 steps, batch 16, lr 1e-4, MLP 1024-1024, rollouts every 20 epochs:
           10 per training object (yaws evenly over 360 deg), horizon 200; RNN 2 x 1000
    cpu    100 epochs x 100 steps, batch 64, lr 1e-3, MLP 1024-1024, every 20 epochs:
           10 rollouts per training object, horizon 200. Image encoders: 40 epochs x 50 steps of
           batch 32, every 10 epochs; RNN: 2 x 400, 4 sequences x 25 steps per epoch
    tiny   20 epochs x 25 steps, batch 64, lr 1e-3, MLP 256-256, one check after the last epoch:
           1 rollout per training object, horizon 30 (a smoke test of the mechanics: nothing lifts
           in 30 steps, so the selection is trivial). Image encoders 4 x 5 steps of batch 8

    python 04_train_bc.py --preset tiny                                    # after 01..03 --preset tiny
    python 04_train_bc.py --preset cpu --benchmark inter                   # Mug D, Pan, Screwdriver
    python 04_train_bc.py --preset cpu --encoder scratch --head rnn        # Scratch-RNN (needs only 01)
    python 04_train_bc.py --preset cpu --encoder cls_gem                   # [CLS]+GeM-MLP (Table III)
    python 04_train_bc.py --preset cpu --references features/refs_M25.npz  # DVK M=25/m=12 (03 --M 25 --m 12)
    python 04_train_bc.py --preset cpu --encoder r3m --weights ~/r3m_50/model.pt
    python 04_train_bc.py --preset paper --benchmark intra --fold 0      # features/references_intra0.npz (03 --fold 0)
    python 04_train_bc.py --preset cpu --seed 1 --eval-rollouts 0          # no rollouts: last epoch kept
    python 04_train_bc.py --preset cpu --encoder state --grip ce --chunk 10  # state-mlp (needs only 01)
    python 04_train_bc.py --preset cpu --seeds 0 1 2 --shard 2/3           # seed 1 of 3 (a rerun resumes per epoch)

Writes runs/<name>/policy.pt (weights, spec, input normalisation, references, backbone, ViT input
size, camera image size, config; see common.save_policy) and runs/<name>/train_log.jsonl (one line
per epoch: loss; and success where rolled out), runs/<name>/checks.json + checks.png (the
rollout checks: lifts k/n per object, 95% Wilson interval, vs epoch) and runs/<name>/resume.pt
(the state after the last epoch; a rerun continues from it). <name> defaults to <benchmark>[<fold>]_<method>_s<seed>
with <method> = <encoder>-<head> (dvk-mlp, scratch-rnn, clsgem-mlp, dvk-mlp-M25m12, ...).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import common as C

TRAIN = {  # paper Sec. V "Evaluation" (600 epochs, roll out every 20) and robomimic's BC defaults
    "paper": dict(epochs=600, steps=500, batch=16, lr=1e-4, hidden=(1024, 1024), eval_every=20, eval_rollouts=10,
                  horizon=C.HORIZON),
    "cpu": dict(epochs=100, steps=100, batch=64, lr=1e-3, hidden=(1024, 1024), eval_every=20, eval_rollouts=10,
                horizon=C.HORIZON),
    "tiny": dict(epochs=20, steps=25, batch=64, lr=1e-3, hidden=(256, 256), eval_every=20, eval_rollouts=1,
                 horizon=30),
}
# Image encoders train a CNN on pixels: far dearer per step on a CPU, so the cpu preset takes fewer,
# smaller steps (stated in the README); paper = robomimic's image defaults (batch 16, lr 1e-4).
IMAGE = {"paper": {}, "cpu": dict(epochs=40, steps=50, batch=32, eval_every=10), "tiny": dict(epochs=4, steps=5, batch=8)}
# BC-RNN (robomimic): LSTM 2 x 1000, sequences of L = 10, GMM with 5 modes; batch = sequences per
# step (each of L images), so the cpu preset takes 4 per step and half the steps of the image MLP.
RNN = {"paper": dict(rnn_hidden=1000, rnn_layers=2, gmm_modes=5, seq_len=10),
       "cpu": dict(rnn_hidden=400, rnn_layers=2, gmm_modes=5, seq_len=10, batch=4, steps=25),
       "tiny": dict(rnn_hidden=64, rnn_layers=2, gmm_modes=5, seq_len=10, batch=2)}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(TRAIN), default="cpu", help="named size of the run (see above)")
    p.add_argument("--benchmark", choices=["inter", "intra"], default="inter", help="which split's training objects")
    p.add_argument("--fold", type=int, default=0, help="intra only: fold 0..3 (test mug A..D left out)")
    p.add_argument("--objects", nargs="+", help="training objects; default: the split's (tiny: the tiny preset's)")
    p.add_argument("--demos", type=Path, default=Path("demos"), help="stage 01's <folder>.npz (proprio, "
                   "actions, images) or <folder>.hdf5, or one robomimic .hdf5 file (01 --export-hdf5)")
    p.add_argument("--features", type=Path, default=Path("features"), help="stage 02's <folder>.npz (keys, cls, gem)")
    p.add_argument("--references", type=Path, help="stage 03's references; default <features>/references.npz "
                   "(intra: <features>/references_intra<fold>.npz)")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="parent folder of runs/<name>/")
    p.add_argument("--name", help="run name; default <benchmark>[<fold>]_<method>_s<seed>, e.g. inter_dvk-mlp_s0")
    p.add_argument("--encoder", choices=list(C.ENCODERS), default="dvk", help="visual state: dvk (keypoints K(I)), dvk_sub (K(I) between patch centres), "
                   "cls / cls_gem (Table III), scratch (ResNet-18 + spatial softmax), sl/dino/r3m/mvp/vc1/soup (pretrained)")
    p.add_argument("--head", choices=list(C.HEADS), default="mlp", help="policy head: mlp (eq. 3) or rnn (LSTM + GMM)")
    C.add_recipe_args(p)                              # --grip, --chunk, --history, --first-frame, ...
    p.add_argument("--weights", help="pretrained encoders: local weight file (default $DVK_CACHE/<published name>)")
    p.add_argument("--hidden", type=int, nargs="+", help="override the MLP's hidden widths (preset: 1024 1024)")
    p.add_argument("--demos-per-object", type=int, help="train on each object's first N demos only (default: all)")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--lr", type=float, help="override the preset's Adam learning rate (on a resumed run: from its next epoch)")
    p.add_argument("--weight-decay", type=float, help="AdamW's decoupled weight decay (default none: the paper's Adam)")
    p.add_argument("--eval-every", type=int, help="override: roll out every k epochs")
    p.add_argument("--eval-rollouts", type=int, help="override: rollouts per training object per check (0: none)")
    p.add_argument("--envs", type=int, default=4, help="environments stepped in lockstep per object during checks")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads; 1 is fastest when other jobs share "
                   "the cores (measured: a busy core stalls every parallel op, batch-4 ViT 69 ms vs 515 ms)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, minibatches, crops and rollouts")
    # many runs in one invocation, in shards, resumed per epoch (common.py "Shards and resume")
    p.add_argument("--seeds", type=int, nargs="+", help="train one run per seed (overrides --seed)")
    p.add_argument("--folds", type=int, nargs="+", help="intra: one run per fold (overrides --fold)")
    p.add_argument("--methods", nargs="+", help="one run per method id (dvk-mlp, scratch-rnn, ...; overrides "
                   "--encoder/--head; an M/m ablation reads features/references_M<M>m<m>.npz unless --references)")
    C.add_shard_args(p, "runs (folds x seeds x methods)", "epochs")
    p.add_argument("--force", action="store_true", help="train from epoch 1 even if runs/<name>/resume.pt holds this run")
    C.add_matmul_dtype_arg(p)
    return p.parse_args()


def training_objects(args) -> list[str]:
    fold = C.intra_fold(args.fold) if args.benchmark == "intra" else None
    if args.objects:
        for n in args.objects:
            C.known_folder(n)                                # an unknown name: one line, close matches
        return [C.canonical_name(n) for n in args.objects]
    if fold:
        return fold["train"]
    return C.PRESETS["tiny"]["objects"] if args.preset == "tiny" else C.INTER_TRAIN


def build_dataset(names, args, refs, resize):
    """obs (T x D states or T x S x S x 3 images), proprio T x 9, actions T x 4 and the episode
    bounds (E + 1 offsets) over all training objects' demos; their camera (size, view) and the dtype
    stage 02 computed the ViT in (bf16 without a ViT state)."""
    obs, proprio, actions, starts, cam, dtypes = [], [], [], [0], set(), set()
    for name in names:
        folder = C.folder_name(name)
        demo = C.load_demos(args.demos, name, args.preset)                        # npz or robomimic HDF5
        bounds = np.asarray(demo["episode_starts"])                               # E + 1 frame offsets
        n_demos = len(bounds) - 1 if args.demos_per_object is None else args.demos_per_object
        if not 0 < n_demos < len(bounds):
            raise C.DVKError(f"--demos-per-object {n_demos}: {args.demos / folder} holds {len(bounds) - 1} demos")
        T = int(bounds[n_demos])                                                  # the first n_demos episodes
        if args.first_frame and "dagger" in C.demo_sources(demo)[:n_demos]:      # 01 --dagger: no rest frame
            raise C.DVKError(f"{args.demos / folder}: a DAgger episode starts where the expert took over, not at the "
                             "scene's first frame, which --first-frame reads; train --first-frame on demos without --dagger")
        state, vit_dtype = C.bc_visual_state(name, demo, args, refs, resize, [C.folder_name(n) for n in names])
        obs.append(state[:T])                                                     # T x D (or T x S x S x 3)
        dtypes.add(vit_dtype or "bf16")
        proprio.append(torch.as_tensor(demo["proprio"][:T], dtype=torch.float32))   # T x 9
        actions.append(torch.as_tensor(demo["actions"][:T], dtype=torch.float32))   # T x 4
        starts += [starts[-1] + int(t) for t in bounds[1:n_demos + 1]]
        cam.add((int(demo["image_size"]), C.camera_view(demo)))
    if len(cam) != 1:
        raise C.DVKError(f"the demos were recorded with different cameras (size, view) {sorted(cam)}; recollect them")
    X = torch.cat(obs)
    if not X.dtype == torch.uint8 and not torch.isfinite(X).all():
        raise C.DVKError("the visual states contain NaN/inf; re-extract the features with 02_extract_features.py --force")
    if len(dtypes) != 1:                                  # the live ViT computes in one dtype for all
        raise C.DVKError(f"the features were extracted in different dtypes {sorted(dtypes)}; re-extract them with one --dtype")
    return X, torch.cat(proprio), torch.cat(actions), np.array(starts), cam.pop(), dtypes.pop()


def main():
    """One run per fold x seed x method (the defaults: one), this shard's share of them."""
    args = parse_args()
    budget = C.WorkBudget(args.stop_after)
    for _, run in C.shard_of(C.training_runs(args), args.shard):
        train(argparse.Namespace(**{**vars(args), **run}), budget)
        if budget.spent:
            print(C.STOPPED)
            return


def train(args, budget):
    # 1. settings and seeding
    C.set_matmul_dtype(args.matmul_dtype)
    image = args.encoder in C.IMAGE_ENCODERS
    cfg = {**TRAIN[args.preset], **(IMAGE[args.preset] if image else {}),
           **(RNN[args.preset] if args.head == "rnn" else {"seq_len": 0})}
    for k in ("epochs", "eval_every", "eval_rollouts", "hidden", "lr", "weight_decay"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    C.check_optimizer(cfg["lr"], cfg.get("weight_decay", 0.0))
    names = C.demo_objects(args.demos, args.objects) or training_objects(args)   # an .hdf5: its object
    intra = args.benchmark == "intra"
    args.references = args.references or C.default_references(args.benchmark, args.fold, args.features)
    privileged = args.encoder in C.PRIVILEGED_STATES
    # only DVK's keypoints read stage 03's references; [CLS] and [CLS]+GeM read stage 02's global
    # token alone; state-mlp and the image encoders (Scratch-MLP, ...) train without either
    refs = C.load_references(args.references, args.preset, args.benchmark, args.fold if intra else None) \
        if args.encoder in C.KEYPOINT_STATES else {
        "reference_features": np.zeros((0, 384), np.float32), "backbone": "none", "image_size": 0, "grid": 0}
    clustered_on = list(refs["objects"]) if "objects" in refs else []
    held_out = [n for n in (C.intra_fold(args.fold)["test"] if intra else []) if C.folder_name(n) in clustered_on]
    if held_out:                    # the test mug's own frames chose the references: a leak
        raise C.DVKError(f"{args.references} was clustered on the held-out {held_out[0]}; run "
                         f"{C.command('03_cluster_references.py', args.preset, benchmark='intra', fold=args.fold)}")
    M, m = (int(refs["M"]), int(refs["m"])) if "M" in refs else (C.M_CANDIDATES, len(refs["reference_features"]))
    method = C.method_id(args.encoder, args.head, M, m)
    name = args.name or f"{args.benchmark}{args.fold if args.benchmark == 'intra' else ''}_{method}_s{args.seed}"
    C.seed_everything(args.seed)
    torch.set_num_threads(args.threads)
    recipe, jitter, augment = C.recipe_spec(args)          # the recipe flags, checked against encoder x head

    # 2. the policy pi(s, z): encoder + head (pretrained trunks load their weights here)
    spec = dict(encoder=args.encoder, head=args.head, hidden=list(cfg["hidden"]), weights=args.weights, **recipe,
                **{k: cfg[k] for k in ("rnn_hidden", "rnn_layers", "gmm_modes", "seq_len") if k in cfg})
    resize = C.ImageEncoder.RESIZE.get(args.encoder) if image else None
    # 3. dataset D_E: visual state (saved features, no ViT) or images, + proprio -> actions
    X, S, Y, starts, (camera_size, camera), vit_dtype = build_dataset(names, args, refs, resize)
    run_dir = C.ensure_writable_dir(args.runs / name)          # after the inputs are checked: no empty run folder
    Y = C.chunk_targets(Y, starts, args.chunk if args.head == "mlp" else 1)         # T x 4 or T x K x 4
    if args.action_frame == "object":                     # each row's targets in its object's frame (X: sin, cos, ...)
        Y = C.action_frame(Y, X[:, :2], to_object=True)
    S = C.with_history(S, starts, args.history, C.HISTORY_OF[args.history_of])     # T x (9 + (K-1) c)
    X_frames = X                                                                   # T x D: each frame's own
    if args.first_frame:                                                           # T x 2D, or T x D ('only')
        X = C.with_first_frame(X, starts, args.first_frame)
    spec["state_dim"] = 0 if image else int(X.shape[1])
    model = C.BCPolicy(spec, load_weights=True)
    model.set_normalisation(None if image else X, S)
    print(f"{C.method_label(method)}: {len(X)} frames ({len(starts) - 1} episodes) of {', '.join(names)}; "
          f"visual input {tuple(X.shape[1:])}, policy input {model.in_dim}, "
          f"{sum(p.numel() for p in model.parameters() if p.requires_grad):,} trainable weights, {camera} camera {camera_size} px")
    opt = C.make_optimizer([p for p in model.parameters() if p.requires_grad], cfg["lr"], cfg.get("weight_decay", 0.0))
    meta = dict(method=method, encoder=args.encoder, head=args.head,
                references=torch.as_tensor(refs["reference_features"]),
                references_digest=C.references_digest(refs["reference_features"]), M=M, m=m,
                backbone=str(refs["backbone"]), vit_image_size=int(refs["image_size"]), grid=int(refs["grid"]),
                vit_dtype=vit_dtype, matmul_dtype=args.matmul_dtype, camera_image_size=camera_size, camera=camera, train_objects=[C.folder_name(n) for n in names],
                benchmark=args.benchmark, fold=args.fold, seed=args.seed, preset=args.preset,
                config={k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()})

    # 4. environments for the rollout checks (checkpoint selection, paper Sec. V)
    envs_by_object, vit_cache = {}, {}
    if cfg["eval_rollouts"] > 0:
        n_env = max(1, min(args.envs, cfg["eval_rollouts"]))
        envs_by_object = {n: [C.make_env(n, camera_size, render=not privileged, seed=args.seed + i, camera=camera)
                              for i in range(n_env)]
                          for n in names}

    # 5. training loop: eq. 3 (MSE) or the GMM's NLL; every eval_every epochs a rollout check, keep the best
    gen = torch.Generator().manual_seed(args.seed)
    resume_key = dict(spec=spec, frames=len(X), **{k: v for k, v in meta.items() if k not in ("references", "config")},
                      config={k: v for k, v in meta["config"].items() if k != "epochs"})
    log, best = C.resume_training(run_dir, resume_key, model, opt, gen, fresh=args.force)   # after its last epoch
    for group in opt.param_groups:          # the resumed optimizer state carries its old lr: --lr wins
        group["lr"] = cfg["lr"]
    t0 = time.time() - (log[-1]["seconds"] if log else 0.0)
    bar = C.progress(range(len(log) + 1, cfg["epochs"] + 1), desc="epochs")
    for epoch in bar:
        losses = []
        for _ in range(cfg["steps"]):
            idx = C.minibatch_index(starts, cfg["batch"], cfg["seq_len"], gen)        # B or B x L
            x = (C.jittered_batch(X_frames, idx, starts, args.first_frame_jitter, args.first_frame, gen)
                 if jitter else X[idx])                                                   # B x D
            x = C.augment_keypoints(x, gen, **augment) if augment else x                  # B x 2m
            loss = model.loss(x, S[idx], Y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
        entry = dict(epoch=epoch, loss=float(np.mean(losses)), seconds=round(time.time() - t0, 2))
        if not np.isfinite(entry["loss"]):
            raise C.DVKError(f"the loss became {entry['loss']} at epoch {epoch}; lower the learning rate")
        check = envs_by_object and (epoch % cfg["eval_every"] == 0 or epoch == cfg["epochs"])
        if check:
            entry["success"], entry["success_per_object"], entry["lifts"] = C.rollout_check(
                model, meta, vit_cache, envs_by_object, cfg, args.seed)
        last_unchecked = not envs_by_object and epoch == cfg["epochs"]           # no rollouts: keep the last
        # >=: on a tie the later, longer-trained checkpoint wins
        if last_unchecked or check and (best is None or entry["success"] >= best["success"]):
            best = entry
            C.save_policy(run_dir / "policy.pt", model, {**meta, "epoch": epoch, "selection": entry})
        log.append(entry)
        C.write_train_log(run_dir / "train_log.jsonl", log)
        if check:
            C.write_check_curve(run_dir, log, best["epoch"])
        C.save_training_state(run_dir, resume_key, model, opt, gen, log, best)     # resume.pt: epoch by epoch
        bar.set_postfix(loss=f"{entry['loss']:.4f}", **({"success": entry["success"]} if check else {}))
        if budget.spend() and epoch < cfg["epochs"]:
            break

    # 6. summary
    for envs in envs_by_object.values():
        for e in envs:
            e.close()
    if len(log) < cfg["epochs"]:
        print(f"{name}: stopped after epoch {len(log)} of {cfg['epochs']}; its state is in {run_dir / C.RESUME_FILE}")
        return
    print(f"loss {log[0]['loss']:.4f} (epoch 1) -> {log[-1]['loss']:.4f} (epoch {len(log)}) in "
          f"{time.time() - t0:.0f} s; kept epoch {best['epoch']} "
          f"({'success %.1f %%' % (100 * best['success']) if 'success' in best else 'not rolled out'})"
          f" -> {run_dir / 'policy.pt'}")


if __name__ == "__main__":
    C.run_main(main)
