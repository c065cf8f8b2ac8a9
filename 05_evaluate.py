"""Stage 05 - closed-loop evaluation, the benchmark tables and plots (paper Sec. V "Evaluation", Sec. VI).

For each object, R rollouts with the object's yaw swept evenly over 360 deg (paper: R = 50),
closed loop: render -> encoder (ViT -> keypoints K(I) for DVK) -> policy -> action, until the
object is lifted 10 cm (success) or the horizon ends. E environments run in lockstep, so each
control step makes ONE batched encoder call for all of them (the ViT dominates the cost); with
--workers each env lives in its own process, so the E envs also step in parallel. Each
seed is a policy trained with that seed (paper: 3 seeds); a method's table gives the per-object
mean +- std over seeds with the lifts k/n over all rollouts and their 95% Wilson interval, the train average and the out-of-distribution average, with the scripted
expert's ceiling beside each object (results/expert_ceiling.json from `01_collect_demos.py
--ceiling`). After the methods asked for, every method evaluated on the benchmark so far is
compared: paper Tables I-II (best bold, second italic), Table III (ablations minus DVK-MLP),
Fig. 4 (per-method deltas to DVK-MLP) and Fig. 5 (box plot over the unseen objects). Presets:
    paper  R=50, horizon 200, seeds 0 1 2        cpu  R=10, horizon 200, seed 0
    tiny   R=2, horizon 30, seed 0, test objects Mug A + Kidcup (no GSO folder: listed as missing)

    python 05_evaluate.py --preset tiny --benchmark inter           # after 04 --preset tiny
    python 05_evaluate.py --preset cpu --benchmark inter            # the 3 training + 21 test objects
    python 05_evaluate.py --preset cpu --methods scratch-mlp scratch-rnn cls-mlp clsgem-mlp
    python 05_evaluate.py --preset paper --benchmark intra          # folds 0..3: runs/intra<k>_dvk-mlp_s<seed>
    python 05_evaluate.py --expert --objects "Mug D" --rollouts 50  # the scripted expert through this harness
    python 05_evaluate.py --methods state-mlp --no-test --rollouts 20  # BC's upper bound on the training objects
    python 05_evaluate.py --methods state-mlp --no-test --ensemble-m 0.01  # chunked policies under ACT's m
    python 05_evaluate.py --methods state-mlp --no-test --ensemble 0 1 2   # three seeds as one policy, actions averaged
    python 05_evaluate.py --preset tiny --envs 1                    # one env at a time (for the timing)
    python 05_evaluate.py --preset cpu --envs 8 --workers --pipeline  # envs in 8 processes, stepping in parallel
    python 05_evaluate.py --preset cpu --rollouts 20 --train-rollouts 10  # issue 12: 20 per test object, 10 per training one
    python 05_evaluate.py --preset cpu --shard 2/4                  # the 2nd of 4 disjoint parts of the rollouts
    python 05_evaluate.py --preset cpu --merge                      # the tables from the parts so far, nothing run

Reads runs/<benchmark>[<fold>]_<method>_s<seed>/policy.pt. Each batch of E rollouts goes into
results/<benchmark>_<method>.parts/shard<i>of<n>.json as it ends (a rerun skips finished rollouts;
--force redoes this shard's, and first takes out its seeds' rollouts from other policies); after every object, all parts so far are merged into
results/<benchmark>_<method>.json (per object, per seed,
per rollout: yaw, success, steps, error), .md (the table), _box.png and
results/<benchmark>_<method>/<group>_<folder>_rollout.png + .gif (first rollout, keypoints drawn;
Fig. 3); then results/<benchmark>_comparison.md, results/ablation.md, <benchmark>_delta.png (Fig. 4)
and <benchmark>_box_all.png (Fig. 5). results/ is --results; the tiny preset's default is
results/tiny/ (git-ignored), away from the committed results.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import common as C

EVAL = {"paper": dict(rollouts=50, horizon=C.HORIZON, seeds=[0, 1, 2]),
        "cpu": dict(rollouts=10, horizon=C.HORIZON, seeds=[0]),
        "tiny": dict(rollouts=2, horizon=30, seeds=[0])}
TINY_TEST = ["Mug A", "Kidcup"]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(EVAL), default="cpu", help="named size (rollouts, horizon, seeds)")
    p.add_argument("--benchmark", choices=["inter", "intra"], default="inter", help="which split")
    p.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3], help="intra: which folds")
    p.add_argument("--objects", nargs="+", help="test objects (inter) or, with --expert, the objects to roll out")
    p.add_argument("--rollouts", type=int, help="R: rollouts per object and seed, yaws evenly over 360 deg")
    p.add_argument("--train-rollouts", type=int, help="rollouts per training object and seed (default: R); must "
                   "divide R: every (R / this)-th of the R yaws, so a later run with all R reuses them")
    p.add_argument("--horizon", type=int, help="steps per rollout (default: the preset's; the task's is 200)")
    p.add_argument("--seeds", type=int, nargs="+", help="training seeds to evaluate (one policy each)")
    p.add_argument("--envs", type=int, default=4, help="E: environments stepped in lockstep (one ViT call per step)")
    p.add_argument("--workers", action="store_true", help="each env in its own process, so the E envs step in "
                   "parallel (~1 GB each; identical rollouts)")
    p.add_argument("--pipeline", action="store_true", help="with --workers: two halves of the envs alternate, one "
                   "stepping while the ViT encodes the other's frames")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads; 1 is fastest when other jobs share "
                   "the cores (measured: a busy core stalls every parallel op, batch-4 ViT 69 ms vs 515 ms)")
    p.add_argument("--methods", nargs="+", default=["dvk-mlp"], help="method ids as 04 names its runs "
                   "(<encoder>-<head>: dvk-mlp, scratch-mlp, scratch-rnn, cls-mlp, clsgem-mlp, dvk-mlp-M25m12, ...)")
    p.add_argument("--ensemble-m", type=float, help="action chunks: temporal-ensembling weight m of exp(-m i), "
                   f"i = 0 the oldest prediction (default {C.LivePolicy.ENSEMBLE_M}; 0 alike, < 0 the newest first)")
    p.add_argument("--smooth", type=float, help="low-pass the executed hand motion, a_t <- b a_(t-1) + (1 - b) a_t "
                   "(0 <= b < 1; default 0: off)")
    p.add_argument("--ensemble", type=int, nargs="+", help="these seeds' policies act as ONE policy, the mean of their "
                   "actions (common.SeedEnsemble); its rollouts are filed under the first seed (instead of --seeds)")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="folder of runs/<name>/policy.pt")
    p.add_argument("--references", type=Path, help="check the policies were trained on this references.npz")
    p.add_argument("--results", type=Path, help="output folder; default results/ (tiny: results/tiny/, git-ignored)")
    p.add_argument("--ceiling", type=Path, help="expert ceiling JSON; default <results>/expert_ceiling.json")
    p.add_argument("--expert", action="store_true", help="evaluate the scripted expert as the policy (harness check)")
    p.add_argument("--no-train", action="store_true", help="skip the training objects' rows")
    p.add_argument("--no-test", action="store_true", help="only the training objects' rows (e.g. a recipe check)")
    p.add_argument("--force", action="store_true", help="re-evaluate rollouts already in the JSON (this shard's); "
                   "rollouts of its seeds by other policies are taken out first (so a stopped rerun resumes without --force)")
    C.add_shard_args(p, "rollouts (object x seed x yaw; each shard writes results/<stem>.parts/, merged into the tables)",
                     "rollouts")
    p.add_argument("--merge", action="store_true", help="run nothing: merge the shards' rollouts so far into the tables, "
                   "under the R, R_train, horizon, seeds, --ensemble-m, --smooth and --ensemble they were run with")
    args = p.parse_args()
    if args.ensemble and args.seeds:
        p.error("--ensemble names the seeds it averages: leave --seeds out")
    if args.smooth is not None and not 0 <= args.smooth < 1:
        p.error(f"--smooth {args.smooth}: the low-pass weight b must be in [0, 1)")
    args.results = args.results or C.default_results(args.preset)
    return args


def groups_of(args, method) -> list[dict]:
    """[{group, run (name without _s<seed>), test objects}] of the benchmark for one method."""
    if args.expert:
        return [dict(group="expert", run=None, test=[], train=args.objects or ["Mug D"])]
    if args.benchmark == "intra":
        return [dict(group=f"fold{k}", run=f"intra{k}_{method}", fold=k, test=C.intra_fold(k)["test"])
                for k in args.folds]
    test = [] if args.no_test else args.objects or (TINY_TEST if args.preset == "tiny" else C.INTER_TEST)
    return [dict(group="inter", run=f"inter_{method}", test=test)]


def locate(name: str) -> tuple[str, str | None]:
    """(folder or name, None) if present; (name, why) for a paper object without assets; an unknown
    name raises (a typo must not pass as 'missing')."""
    if name not in C.PAPER_OBJECTS and name not in C.available_folders():
        C.resolve_object(name, download=False)                # raises with close matches
    try:
        return C.resolve_object(name, download=False).name, None
    except C.DVKError:
        return name, ("no asset: no scanned object identified" if C.PAPER_OBJECTS.get(name, "") is None
                      else "not in DVK_ASSETS")


def load_seed_policies(args, group, seeds):
    """{seed: (model, meta)} of a group; checks backbone / references against --references."""
    out = {}
    for s in seeds:
        path = args.runs / f"{group['run']}_s{s}" / "policy.pt"
        bench = f"--benchmark intra --fold {group['fold']}" if "fold" in group else "--benchmark inter"
        enc, head, M, m = C.parse_method(group["run"].split("_", 1)[1])
        train = (f"python 04_train_bc.py --preset {args.preset} {bench} --encoder {enc} --head {head} --seed {s} "
                 f"--runs {args.runs}")
        how = train
        if M:                                        # an M/m ablation trains on its own references
            refs_mm = f"features/references_M{M}m{m}.npz"
            how = (f"{C.command('03_cluster_references.py', args.preset, M=M, m=m, out=refs_mm)} && "
                   f"{train} --references {refs_mm}")
        model, meta = C.load_policy(path, how)
        if args.references is not None and meta["encoder"] in C.KEYPOINT_STATES:
            C.check_references(path, meta, args.references, args.preset, train)
        meta["record"] = C.policy_record(model, meta)   # its digest, once per policy (kept beside its rollouts)
        out[s] = (model, meta)
    return out


def evaluate_object(folder, args, cfg, policies, todo, part, key, info, budget):
    """Run this shard's unfinished rollouts [(seed, yaw index)] of one object, E at a time in
    lockstep; each batch goes into the shard's part file as soon as it ends (a rerun skips it).
    Returns the recorded first rollout (seed 0's yaw 0, keypoints drawn) or None."""
    meta0 = next(iter(policies.values()))[1] if policies else None
    size = meta0["camera_image_size"] if meta0 else 96
    camera = C.recorded_camera(meta0) if meta0 else C.DEFAULT_CAMERA       # the demos' camera
    n_env = max(1, min(args.envs, max(sum(s == t for t, _ in todo) for s, _ in todo)))
    render = not args.expert and not (meta0 and meta0["encoder"] in C.PRIVILEGED_STATES)    # state-mlp: no camera
    envs = (C.start_env_workers(folder, size, n_env, render=render, camera=camera) if args.workers
            else [C.make_env(folder, size, render=render, seed=i, camera=camera) for i in range(n_env)])
    yaws, recorded, vit_cache, n_done = C.even_yaws(cfg["rollouts"]), None, {}, 0
    try:
        with C.progress(desc=f"{info['group']} {info['name']}", unit="step", total=len(todo) * cfg["horizon"]) as bar:
            for s in cfg["seeds"]:
                js = [j for t, j in todo if t == s]
                if not js:
                    continue
                if args.expert:
                    policy = C.ExpertPolicy(envs)
                else:
                    C.set_matmul_dtype(policies[s][1].get("matmul_dtype", C.MATMUL_DTYPE_DEFAULT))
                    policy = C.make_live_policy(*policies[s], vit_cache, args.ensemble_m, args.smooth)
                for c in range(0, len(js), n_env):
                    batch, t0 = js[c:c + n_env], time.time()
                    vit0 = sum(e.seconds for e in vit_cache.values())
                    first = render and s == cfg["seeds"][0] and batch[0] == 0
                    rs = C.run_lockstep(envs, policy, [yaws[j] for j in batch], cfg["horizon"], record=int(first),
                                        bar=bar, pipeline=args.pipeline)
                    recorded = recorded or (rs[0] if rs[0].frames else None)
                    dt = round(time.time() - t0, 2)
                    part.add(key, info, s, [dict(yaw_deg=r.yaw_deg, success=r.success, steps=r.steps,
                                                 **({"error": r.error} if r.error else {})) for r in rs],
                             dict(env_steps=sum(r.steps for r in rs), wall_s=dt, loop_s=dt, envs=n_env,
                                  vit_s=round(sum(e.seconds for e in vit_cache.values()) - vit0, 2),
                                  workers=args.workers, pipeline=args.pipeline), policies[s][1]["record"] if policies else None)
                    n_done += len(batch)
                    bar.update(n_done * cfg["horizon"] - bar.n)     # finished rollouts' unused steps count as done
                    if budget.spend(len(batch)):
                        return recorded
    finally:                                        # also on Ctrl-C: no env worker left behind
        for e in envs:
            e.close()
    return recorded


def evaluate_method(args, cfg, method, out, ceiling, budget) -> Path:
    """Steps 2-4 for one method: its policies, this shard's part of the R rollouts x S seeds per
    object (a rerun skips finished rollouts), everything that exists merged into the table, box plot
    and rollout strips."""
    bench = "expert" if args.expert else args.benchmark
    stem = bench if args.expert else f"{bench}_{method}"
    json_path = out / f"{stem}.json"
    if args.merge:
        cfg = C.saved_settings(json_path, args, cfg)
    header = dict(benchmark=bench, method="expert" if args.expert else method, preset=args.preset,
                  rollouts=cfg["rollouts"], horizon=cfg["horizon"], seeds=cfg["seeds"],
                  **({"train_rollouts": cfg["train_rollouts"]} if cfg["train_rollouts"] != cfg["rollouts"] else {}))
    for k, default in (("ensemble_m", C.LivePolicy.ENSEMBLE_M), ("smooth", 0.0), ("ensemble", None)):   # kept apart
        v = cfg.get(k, getattr(args, k))                                            # from the default's (no key)
        header.update({k: v} if v is not None and v != default else {})
    config = {k: header[k] for k in ("rollouts", "horizon", "ensemble_m", "smooth", "ensemble") if k in header}

    # 2. the plan: groups (folds), their policies and objects; unknown names fail here (--merge: none)
    plan = []
    for g in [] if args.merge else groups_of(args, method):
        policies = {} if args.expert else load_seed_policies(args, g, cfg["seeds"])
        if header.get("ensemble"):                   # the seeds as one policy, filed under the first
            ens = C.SeedEnsemble([load_seed_policies(args, g, [s])[s] for s in header["ensemble"]])
            policies = {cfg["seeds"][0]: (ens, ens.meta)}
        train = g.get("train") or ([] if args.no_train else next(iter(policies.values()))[1]["train_objects"])
        for role, names in (("train", train), ("test", g["test"])):
            for name in names:
                folder, why = locate(name)
                info = dict(name=C.display_name(folder), folder=folder, group=g["group"], role=role)
                plan.append((f"{g['group']}/{folder}", dict(info, **({"missing": why} if why else {})), policies))
        meta = next(iter(policies.values()))[1] if policies else {}
        header.update(matmul_dtype=meta.get("matmul_dtype", C.MATMUL_DTYPE_DEFAULT),
                      **({"vit_dtype": meta.get("vit_dtype", "bf16")} if meta.get("encoder") in C.VIT_STATES else {}))
    done, rolled_by = ({}, {}) if args.force else C.finished_rollouts(json_path, config)   # a broken JSON fails here
    strips = C.ensure_writable_dir(out / stem)
    present = [key for key, info, _ in plan if "missing" not in info]
    stride = C.rollout_stride(cfg["rollouts"], cfg["train_rollouts"])
    strides = {key: stride for key, info, _ in plan if info["role"] == "train"}
    mine = [u for _, u in C.shard_of(C.rollout_units(present, cfg["seeds"], cfg["rollouts"], strides), args.shard)]
    for key, info, policies in plan:            # a seed resumed with another policy fails here, before any work
        for s, (_, meta) in policies.items():
            if any(u[:2] == (key, s) and u not in done for u in mine):
                C.check_same_policy(json_path, key, s, meta["record"], rolled_by,
                                    any(k == key and t == s for k, t, _ in done))
    if args.force:                  # a forced rerun never leaves another policy's rollouts in a seed it redoes
        gone = C.purge_other_policies(json_path, {(key, s): meta["record"]["digest"] for key, info, policies in plan
                                                  if "missing" not in info for s, (_, meta) in policies.items()})
        if gone:
            print(f"{stem}: --force took out {gone} rollouts of other policies for the seeds it reruns")
    part = C.ShardPart(json_path, args.shard, header, fresh=args.force) if plan else None

    # 3. per object: this shard's rollouts not yet done, merged into the results after each object
    for key, info, policies in plan:
        if "missing" in info:
            part.add(key, info, cfg["seeds"][0], [])          # every shard lists it (missing: looked again)
            continue
        todo = [(s, j) for k, s, j in mine if k == key and (k, s, j) not in done]
        if not todo:
            if any(k == key for k, _, _ in mine):
                print(f"{stem} {key}: already evaluated, skipping (--force to redo)")
            continue
        recorded = evaluate_object(info["folder"], args, cfg, policies, todo, part, key, info, budget)
        if recorded is not None:
            C.write_strip(strips / f"{info['group']}_{info['folder']}_rollout", recorded)
        e = C.merge_results(json_path, header, {k: i for k, i, _ in plan})["objects"][key]
        t = e["timing"]
        print(f"{e['name']:>18}: success % {C.result_cell(e)}, {t['env_steps']} env steps in "
              f"{t['loop_s']:.1f} s = {t['steps_per_s']:.2f} steps/s with {t['envs']} envs in lockstep"
              + (f" (ViT-only bound {t['vit_only_steps_per_s']} steps/s)" if t["vit_only_steps_per_s"] else ""))
        if budget.spent:
            break

    # 4. the table and the box plot, from every shard's rollouts so far
    results = C.merge_results(json_path, header, {k: i for k, i, _ in plan})
    C.write_table(out / f"{stem}.md", results, ceiling)
    C.write_box_plot(out / f"{stem}_box.png", {results["method"]: results})
    print((out / f"{stem}.md").read_text())
    print(f"wrote {json_path}, {out / f'{stem}.md'}, {out / f'{stem}_box.png'} and rollout strips in {strips}")
    return json_path


def main():
    # 1. settings
    args = parse_args()
    cfg = dict(EVAL[args.preset])
    for k in ("rollouts", "horizon", "seeds"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    cfg["train_rollouts"] = args.train_rollouts or cfg["rollouts"]
    C.rollout_stride(cfg["rollouts"], cfg["train_rollouts"])     # R_train must divide R: fails here, before any work
    if args.expert:
        cfg["seeds"] = [0]
    if args.ensemble:
        cfg["seeds"] = args.ensemble[:1]
    if args.pipeline and not args.workers:
        raise C.DVKError("--pipeline alternates worker processes: add --workers")
    if cfg["rollouts"] < 1 or cfg["horizon"] < 1 or args.envs < 1:
        raise C.DVKError("--rollouts, --horizon and --envs must be >= 1")
    for method in args.methods:                      # a typo fails here, before any work or folder
        C.parse_method(method)
    out = args.results                               # created by the first write, after the policies load
    ceiling_path = args.ceiling or out / "expert_ceiling.json"
    ceiling = C.load_json(ceiling_path, C.command("01_collect_demos.py", args.preset, ceiling=True,
                                                  results=out)) if ceiling_path.exists() else {}
    C.seed_everything(0)
    torch.set_num_threads(args.threads)

    # 2-4. each method: its policies through the closed loop (this shard's rollouts), its table
    budget = C.WorkBudget(args.stop_after)
    for method in (["expert"] if args.expert else args.methods):
        evaluate_method(args, cfg, method, out, ceiling, budget)
        if budget.spent:
            print(C.STOPPED)
            break

    # 5. all methods evaluated on this benchmark so far: comparison, ablations, Figs. 4-5
    if not args.expert:
        C.write_comparison(out, args.benchmark, ceiling)


if __name__ == "__main__":
    C.run_main(main)
