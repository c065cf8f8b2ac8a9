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
    python 05_evaluate.py --preset tiny --envs 1                    # one env at a time (for the timing)
    python 05_evaluate.py --preset cpu --envs 8 --workers --pipeline  # envs in 8 processes, stepping in parallel

Reads runs/<benchmark>[<fold>]_<method>_s<seed>/policy.pt. Writes, after every object (a rerun skips
finished objects; --force redoes them): results/<benchmark>_<method>.json (per object, per seed,
per rollout: yaw, success, steps, error), .md (the table), _box.png and
results/<benchmark>_<method>/<group>_<folder>_rollout.png + .gif (first rollout, keypoints drawn;
Fig. 3); then results/<benchmark>_comparison.md, results/ablation.md, <benchmark>_delta.png (Fig. 4)
and <benchmark>_box_all.png (Fig. 5).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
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
    p.add_argument("--runs", type=Path, default=Path("runs"), help="folder of runs/<name>/policy.pt")
    p.add_argument("--references", type=Path, help="check the policies were trained on this references.npz")
    p.add_argument("--results", type=Path, default=Path("results"), help="output folder")
    p.add_argument("--ceiling", type=Path, help="expert ceiling JSON; default <results>/expert_ceiling.json")
    p.add_argument("--expert", action="store_true", help="evaluate the scripted expert as the policy (harness check)")
    p.add_argument("--no-train", action="store_true", help="skip the training objects' rows")
    p.add_argument("--no-test", action="store_true", help="only the training objects' rows (e.g. a recipe check)")
    p.add_argument("--force", action="store_true", help="re-evaluate objects already in the JSON")
    return p.parse_args()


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
        if args.references is not None and meta["encoder"] in C.VIT_STATES:
            refs = C.load_npz(args.references, C.command("03_cluster_references.py", args.preset, out=args.references),
                              require=("reference_features", "backbone"))
            if (str(refs["backbone"]), C.references_digest(refs["reference_features"])) != (
                    meta["backbone"], meta["references_digest"]):
                raise C.DVKError(f"{path} was trained on another backbone / reference set ({meta['backbone']}, "
                                 f"{meta['references_digest']}) than {args.references} ({refs['backbone']}, "
                                 f"{C.references_digest(refs['reference_features'])}); retrain it: {train} "
                                 f"--references {args.references}")
        out[s] = (model, meta)
    return out


def evaluate_object(folder, args, cfg, policies, bar_desc):
    """{seed: [rollout dicts]}, the recorded first rollout and timing, for one object."""
    meta0 = next(iter(policies.values()))[1] if policies else None
    size = meta0["camera_image_size"] if meta0 else 96
    n_env = max(1, min(args.envs, cfg["rollouts"]))
    render = not args.expert and not (meta0 and meta0["encoder"] in C.PRIVILEGED_STATES)    # state-mlp: no camera
    envs = (C.start_env_workers(folder, size, n_env, render=render) if args.workers
            else [C.make_env(folder, size, render=render, seed=i) for i in range(n_env)])
    yaws, seeds, recorded, vit_s, t0, steps = C.even_yaws(cfg["rollouts"]), {}, None, 0.0, time.time(), 0
    vit_cache, loop_s = {}, 0.0
    try:
        budget = cfg["rollouts"] * cfg["horizon"]       # env steps per seed if no rollout ends early
        run_seeds = cfg["seeds"] if not args.expert else [0]
        with C.progress(desc=bar_desc, unit="step", total=budget * len(run_seeds)) as bar:
            for i_seed, s in enumerate(run_seeds):
                if args.expert:
                    policy = C.ExpertPolicy(envs)
                else:
                    policy = C.make_live_policy(*policies[s], vit_cache)
                t_loop = time.time()
                rs = C.run_lockstep(envs, policy, yaws, cfg["horizon"], record=0 if args.expert or recorded or not render else 1, bar=bar,
                                    pipeline=args.pipeline)
                loop_s += time.time() - t_loop
                recorded = recorded or (rs[0] if rs[0].frames else None)
                seeds[str(s)] = [dict(yaw_deg=r.yaw_deg, success=r.success, steps=r.steps,
                                      **({"error": r.error} if r.error else {})) for r in rs]
                steps += sum(r.steps for r in rs)
                bar.update(budget * (i_seed + 1) - bar.n)   # finished rollouts' unused steps count as done
    finally:                                        # also on Ctrl-C: no env worker left behind
        for e in envs:
            e.close()
    vit_s = sum(e.seconds for e in vit_cache.values())
    wall = time.time() - t0
    timing = dict(env_steps=steps, wall_s=round(wall, 2), loop_s=round(loop_s, 2), vit_s=round(vit_s, 2), envs=n_env,
                  workers=args.workers, pipeline=args.pipeline,
                  steps_per_s=round(steps / loop_s, 3), vit_only_steps_per_s=round(steps / vit_s, 3) if vit_s else None)
    return seeds, recorded, timing


# --- table, plot, strips ------------------------------------------------------------------------

class Rate(NamedTuple):
    """One table cell: per-seed success rates (S,) and the pooled lifts k of n rollouts."""
    seeds: np.ndarray
    k: int
    n: int

    @property
    def mean(self) -> float:
        return float(np.mean(self.seeds))

    @property
    def interval(self) -> tuple[float, float]:          # 95% Wilson over the pooled rollouts
        return C.wilson(self.k, self.n)


def rate_of(entry) -> Rate:
    """An object's Rate over every seed's rollouts."""
    rs = list(entry["seeds"].values())
    return Rate(np.array([np.mean([r["success"] for r in x]) for x in rs]),
                sum(r["success"] for x in rs for r in x), sum(len(x) for x in rs))


def ceiling_cell(folder: str, ceiling: dict) -> str:
    if folder in ceiling:
        c = ceiling[folder]
        return f"{100 * c['rate']:.1f} ({len(c['yaws_deg'])} yaws)"
    if folder not in C.available_folders():
        return "n/a (no asset)"
    return "not measured"


def fmt(rate: Rate) -> str:
    """'40.0 (4/10, 17-69)': mean % (± std over seeds when several), lifts k/n, 95% Wilson interval %."""
    lo, hi = rate.interval
    sd = f" ± {100 * np.std(rate.seeds):.1f}" if len(rate.seeds) > 1 else ""
    return f"{100 * rate.mean:.1f}{sd} ({rate.k}/{rate.n}, {100 * lo:.0f}-{100 * hi:.0f})"


def role_averages(results: dict) -> dict:
    """{role: Rate} of one method: per-seed mean over that role's present objects, lifts pooled."""
    per = {}
    for e in results["objects"].values():
        if "missing" not in e:
            per.setdefault(e["role"], []).append(rate_of(e))
    return {r: Rate(np.mean([x.seeds for x in v], axis=0), sum(x.k for x in v), sum(x.n for x in v))
            for r, v in per.items()}


def object_label(e: dict) -> str:
    return e["name"] + (f" ({e['group']})" if e["group"].startswith("fold") else "")


def write_markdown(path: Path, lines: list) -> None:
    C.write_atomic(path, lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))


def write_table(path: Path, results: dict, ceiling: dict) -> None:
    """Markdown in the paper's format (Tables I-II): Train rows, Test rows, Train Avg., OOD Avg."""
    col = "Scripted expert" if results["benchmark"] == "expert" else C.method_label(results["method"])
    lines = [f"# {results['benchmark']} benchmark: {col}, preset {results['preset']}", "",
             f"Success rate (%) over {results['rollouts']} rollouts per object and seed (yaw swept over 360°), "
             f"horizon {results['horizon']} steps, mean ± std over seeds {results['seeds']}; in brackets the lifts over all "
             f"rollouts and their 95% Wilson interval (%). "
             f"Expert ceiling: the scripted expert's success over evenly spaced yaws (01_collect_demos.py --ceiling).",
             "", f"| Split | Object | {col} | Expert ceiling |", "|---|---|---|---|"]
    for role, label in (("train", "Train"), ("test", "Test")):
        for e in sorted(results["objects"].values(), key=lambda e: e["group"]):     # intra: fold by fold
            if e["role"] == role:
                cell = f"missing ({e['missing']})" if "missing" in e else fmt(rate_of(e))
                lines.append(f"| {label} | {object_label(e)} | {cell} | {ceiling_cell(e['folder'], ceiling)} |")
    n = {r: sum(e["role"] == r and "missing" not in e for e in results["objects"].values()) for r in ("train", "test")}
    for role, avg in role_averages(results).items():
        label = "Train Avg." if role == "train" else "Out-Of-Distribution Avg."
        lines.append(f"| {label} | ({n[role]} object{'s' if n[role] != 1 else ''}) | {fmt(avg)} | |")
    missing = [e["name"] for e in results["objects"].values() if "missing" in e]
    lines += ["", f"Missing (not evaluated, not in the averages): {', '.join(missing) if missing else 'none'}.", ""]
    write_markdown(path, lines)


def load_methods(out: Path, bench: str) -> dict:
    """{method: results} of every method evaluated on `bench` in `out`, DVK-MLP first."""
    found = {}
    for p in sorted(out.glob(f"{bench}_*.json")):
        r = C.load_json(p, f"python 05_evaluate.py --benchmark {bench} --results {out} --force")
        if r.get("benchmark") == bench and "method" in r:
            found[r["method"]] = r
    return dict(sorted(found.items(), key=lambda kv: (kv[0] != "dvk-mlp", kv[0])))


def is_ablation(method: str) -> bool:
    return method.startswith(("cls", "dvk-mlp-M"))


def write_comparison(out: Path, bench: str, ceiling: dict) -> None:
    """Paper Tables I-II (all methods side by side, highest **bold**, second *italic*), Table III
    (ablations as differences to DVK), Fig. 4 (per-method deltas) and Fig. 5 (box plot)."""
    runs = load_methods(out, bench)
    if not runs:
        return
    methods = list(runs)
    rows = {}                                         # key -> (role, label, folder, {method: rates|None})
    for m, r in runs.items():
        for key, e in r["objects"].items():
            row = rows.setdefault(key, (e["role"], object_label(e), e["folder"], {}))
            row[3][m] = None if "missing" in e else rate_of(e)
    avgs = {m: role_averages(r) for m, r in runs.items()}

    def cells(values: dict) -> list:
        # ties share a mark; no mark when nothing succeeded (an all-zero row would be all bold)
        means = sorted({round(100 * v.mean, 1) for v in values.values() if isinstance(v, Rate)} - {0.0},
                       reverse=True) + [None, None]
        out_ = []
        for m in methods:
            v = values.get(m, "n/a")
            if not isinstance(v, Rate):
                out_.append("missing" if v is None else v)
                continue
            c, mu = fmt(v), round(100 * v.mean, 1)
            out_.append(f"**{c}**" if mu == means[0] and len(values) > 1 else f"*{c}*" if mu == means[1] else c)
        return out_

    lines = [f"# {bench} benchmark: all methods", "",
             "Success rate (%), mean ± std over seeds (lifts/rollouts pooled over seeds, 95% Wilson interval in %); per method its own rollouts/seeds (listed below). "
             "Per row the highest mean is **bold**, the second highest *italic*.", "",
             "| Split | Object | " + " | ".join(C.method_label(m) for m in methods) + " | Expert ceiling |",
             "|---|---|" + "---|" * (len(methods) + 1)]
    for role, label in (("train", "Train"), ("test", "Test")):
        for key, (r_, name, folder, values) in sorted(rows.items(), key=lambda kv: kv[0].split("/")[0]):
            if r_ == role:
                lines.append(f"| {label} | {name} | " + " | ".join(cells(values)) + f" | {ceiling_cell(folder, ceiling)} |")
    for role, label in (("train", "Train Avg."), ("test", "Out-Of-Distribution Avg.")):
        lines.append(f"| {label} | | " + " | ".join(cells({m: a.get(role, "n/a") for m, a in avgs.items()})) + " | |")
    lines += [""] + [f"- {C.method_label(m)}: preset {r['preset']}, {r['rollouts']} rollouts x seeds {r['seeds']}, "
                     f"horizon {r['horizon']}" for m, r in runs.items()]
    write_markdown(out / f"{bench}_comparison.md", lines)
    write_ablation_table(out)
    if "dvk-mlp" in avgs and len(methods) > 1:
        write_delta_chart(out / f"{bench}_delta.png", bench, avgs)
    write_box_plot(out / f"{bench}_box_all.png", runs, roles=("test",))
    print("\n".join(lines))


def write_ablation_table(out: Path) -> None:
    """Paper Table III: each ablation's average success minus DVK-MLP's (percentage points), on
    the benchmarks where both were evaluated."""
    diffs = {}                                        # method -> {(bench, role): pp}
    for bench in ("intra", "inter"):
        avgs = {m: role_averages(r) for m, r in load_methods(out, bench).items()}
        if "dvk-mlp" not in avgs:
            continue
        for m, a in avgs.items():
            if is_ablation(m):
                for role in ("train", "test"):
                    if role in a and role in avgs["dvk-mlp"]:
                        diffs.setdefault(m, {})[bench, role] = 100 * (a[role].mean - avgs["dvk-mlp"][role].mean)
    cols = [(b, r) for b in ("intra", "inter") for r in ("train", "test") if any((b, r) in d for d in diffs.values())]
    lines = ["# Ablations (paper Table III): average success minus DVK-MLP's, percentage points", "",
             "| Ablation | " + " | ".join(f"{b} {r}" for b, r in cols) + " |", "|---|" + "---|" * len(cols)]
    lines += [f"| {C.method_label(m)} | " + " | ".join(f"{d[c]:+.1f}" if c in d else "" for c in cols) + " |"
              for m, d in diffs.items()]
    write_markdown(out / "ablation.md", lines if diffs else lines[:2] + ["No ablation evaluated beside DVK-MLP yet."])


def delta_interval(a: Rate | None, b: Rate | None) -> tuple[float, float, float]:
    """a - b in percentage points with Newcombe's 95% interval from the two Wilson intervals."""
    if a is None or b is None:
        return (np.nan,) * 3
    (la, ua), (lb, ub), pa, pb = a.interval, b.interval, a.k / a.n, b.k / b.n
    d = pa - pb
    return 100 * d, 100 * (d - np.hypot(pa - la, ub - pb)), 100 * (d + np.hypot(ua - pa, pb - lb))


def write_delta_chart(path: Path, bench: str, avgs: dict) -> None:
    """Paper Fig. 4: each method's train and out-of-distribution average relative to DVK-MLP."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    others = [m for m in avgs if m != "dvk-mlp"]
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(others), 3.2))
    for j, (role, colour) in enumerate((("train", "tab:blue"), ("test", "tab:orange"))):
        d = [delta_interval(avgs[m].get(role), avgs["dvk-mlp"].get(role)) for m in others]   # (diff, lo, hi) pp
        x = np.arange(len(others)) + (j - 0.5) * 0.38
        ax.bar(x, [v[0] for v in d], 0.38, color=colour, label="train" if role == "train" else "out-of-distribution")
        ax.errorbar(x, [v[0] for v in d], yerr=np.abs(np.array([[v[1] for v in d], [v[2] for v in d]]) - [v[0] for v in d]),
                    fmt="none", ecolor="k", capsize=2, lw=0.8)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(range(len(others)), [C.method_label(m) for m in others], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("success − DVK-MLP (pp)")
    ax.set_title(f"{bench}: relative to DVK-MLP", fontsize=9)
    ax.legend(fontsize=7)
    C.save_figure_atomic(fig, path)


def write_box_plot(path: Path, runs: dict, roles=("train", "test")) -> None:
    """Paper Fig. 5: the distribution of per-object success (objects of `roles`) per method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = []
    for m, r in runs.items():
        for role in roles:
            v = [rate_of(e) for e in r["objects"].values() if e["role"] == role and "missing" not in e]
            if v:
                label = C.method_label(m) if m != "expert" else "expert"
                cols.append((f"{label}\n{role} ({len(v)})" if len(roles) > 1 else f"{label} ({len(v)})", v))
    fig, ax = plt.subplots(figsize=(1.5 + 1.1 * len(cols), 3.2))
    if cols:
        ax.boxplot([[100 * x.mean for x in v] for _, v in cols], tick_labels=[c for c, _ in cols], whis=(5, 95))
        for i, (_, v) in enumerate(cols):          # each object: its rate and 95% Wilson interval
            x = i + 1 + np.linspace(-0.15, 0.15, len(v))
            p = np.array([100 * r.mean for r in v])
            lohi = 100 * np.array([r.interval for r in v]).T
            ax.errorbar(x, p, yerr=np.abs(lohi - p), fmt="o", ms=3, alpha=0.6, lw=0.7, capsize=1.5)
    ax.tick_params(axis="x", labelsize=7)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title(f"{next(iter(runs.values()))['benchmark']} ({next(iter(runs.values()))['preset']})", fontsize=9)
    C.save_figure_atomic(fig, path)


def write_strip(stem: Path, rollout: C.Rollout, n: int = 8) -> None:
    """Paper Fig. 3: frames of one rollout with the m keypoints as filled coloured dots (PNG strip +
    GIF); each panel is labelled with its step, the object's yaw and the rollout's outcome."""
    from matplotlib import colormaps
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=13)
    scale, frames, m = 3, [], len(rollout.keypoints[0]) if rollout.keypoints else 0
    colours = [tuple(int(255 * c) for c in colormaps["hsv"](k / max(m, 1))[:3]) for k in range(m)]
    outcome = f"lifted at step {rollout.steps}" if rollout.success else f"not lifted in {rollout.steps} steps"
    for t, (img, kp) in enumerate(zip(rollout.frames, rollout.keypoints or [None] * len(rollout.frames))):
        im = Image.fromarray(img).resize((img.shape[1] * scale, img.shape[0] * scale), Image.NEAREST)
        d, W, H = ImageDraw.Draw(im), im.size[0], im.size[1]
        if kp is not None:
            for (x, y), col in zip(kp, colours):                 # [-1, 1] -> pixels
                u, v = (x + 1) / 2 * W, (y + 1) / 2 * H
                d.ellipse([u - 5, v - 5, u + 5, v + 5], fill=col, outline=(0, 0, 0), width=1)
        d.rectangle([0, 0, W, 34], fill=(0, 0, 0))
        d.text((4, 1), f"step {t}   yaw {rollout.yaw_deg:.0f} deg", fill=(255, 255, 255), font=font)
        d.text((4, 17), outcome, fill=(120, 255, 120) if rollout.success else (255, 150, 150), font=font)
        frames.append(im)
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(int)
    strip = Image.new("RGB", (frames[0].size[0] * len(idx), frames[0].size[1]))
    for j, i in enumerate(idx):
        strip.paste(frames[i], (j * frames[0].size[0], 0))
    for suffix, save in ((".png", lambda p: strip.save(p, format="PNG")),
                         (".gif", lambda p: frames[0].save(p, format="GIF", save_all=True, append_images=frames[1::2],
                                                          duration=100, loop=0))):
        C.write_atomic(stem.with_name(stem.name + suffix), save)


def evaluate_method(args, cfg, method, out, ceiling) -> Path:
    """Steps 2-4 for one method: its policies, R rollouts x S seeds per object (each object written
    as soon as it is done; a rerun skips finished ones), its table, box plot and rollout strips."""
    bench = "expert" if args.expert else args.benchmark
    stem = bench if args.expert else f"{bench}_{method}"
    json_path = out / f"{stem}.json"

    # 2. the plan: groups (folds), their policies and objects; unknown names fail here
    plan = []
    for g in groups_of(args, method):
        policies = {} if args.expert else load_seed_policies(args, g, cfg["seeds"])
        train = g.get("train") or ([] if args.no_train else next(iter(policies.values()))[1]["train_objects"])
        for role, names in (("train", train), ("test", g["test"])):
            for name in names:
                folder, why = locate(name)
                plan.append((g["group"], role, name, folder, why, policies))
    rerun = f"python 05_evaluate.py --preset {args.preset} --benchmark {args.benchmark} --results {out}"
    results = C.load_json(json_path, rerun) if json_path.exists() else {}
    same = {k: results.get(k) for k in ("rollouts", "horizon", "seeds")} == {k: cfg[k] for k in ("rollouts", "horizon", "seeds")}
    if not same and results:
        print(f"{json_path}: made with other rollouts/horizon/seeds; starting it afresh")
    results = results if same and not args.force else {}
    results.update(benchmark=bench, method="expert" if args.expert else method, preset=args.preset,
                   rollouts=cfg["rollouts"], horizon=cfg["horizon"], seeds=cfg["seeds"],
                   objects=results.get("objects", {}))
    strips = C.ensure_writable_dir(out / stem)

    # 3. per object: R rollouts x S seeds, written as soon as the object is done
    for group, role, name, folder, why, policies in plan:
        key = f"{group}/{folder}"
        if not args.force and key in results["objects"] and "missing" not in results["objects"][key]:  # missing: look again
            print(f"{stem} {key}: already evaluated, skipping (--force to redo)")
            continue
        entry = dict(name=C.display_name(folder), folder=folder, group=group, role=role)
        if why:
            entry["missing"] = why
        else:
            entry["seeds"], recorded, entry["timing"] = evaluate_object(folder, args, cfg, policies, f"{group} {entry['name']}")
            if recorded is not None:
                write_strip(strips / f"{group}_{folder}_rollout", recorded)
            t = entry["timing"]
            print(f"{entry['name']:>18}: success % {fmt(rate_of(entry))}, {t['env_steps']} env steps in "
                  f"{t['loop_s']:.1f} s = {t['steps_per_s']:.2f} steps/s with {t['envs']} envs in lockstep"
                  + (f" (ViT-only bound {t['vit_only_steps_per_s']} steps/s)" if t["vit_only_steps_per_s"] else ""))
        # re-read before writing: another 05 (e.g. a second fold's lane) may have added its objects meanwhile
        on_disk = C.load_json(json_path, rerun) if json_path.exists() else {}
        if all(on_disk.get(k) == results[k] for k in ("rollouts", "horizon", "seeds")):
            results["objects"] = {**on_disk.get("objects", {}), **results["objects"]}
        results["objects"][key] = entry
        C.save_json_atomic(json_path, results)
        write_table(out / f"{stem}.md", results, ceiling)

    # 4. the table and the box plot
    write_table(out / f"{stem}.md", results, ceiling)
    write_box_plot(out / f"{stem}_box.png", {results["method"]: results})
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
    if args.expert:
        cfg["seeds"] = [0]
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

    # 2-4. each method: its policies through the closed loop, its table
    for method in (["expert"] if args.expert else args.methods):
        evaluate_method(args, cfg, method, out, ceiling)

    # 5. all methods evaluated on this benchmark so far: comparison, ablations, Figs. 4-5
    if not args.expert:
        write_comparison(out, args.benchmark, ceiling)


if __name__ == "__main__":
    C.run_main(main)
