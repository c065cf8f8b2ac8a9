"""Which of the expert's plans lift an object at each yaw: the map behind its choice of plan.

The scripted expert (common.ScriptedExpert) rehearses its ranked pinches in order and, where none
lifts, turns the object first. Its choice then depends on how a try *would have* gone, which no
state shows: State-MLP fails the screwdriver at the yaws where the choice jumps (README, "One target
per state"). This sweep rehearses a fixed list of plans at every yaw of an even grid (camera off, no
noise, the object at the centre) and records which lift, then compares two ways to choose:

- the rehearsal's order (what 01 does): the first plan of the list that lifts;
- the fewest switches around the circle (common.fewest_switches): a plan per yaw, among those that
  lift there, changing plan as rarely as possible (among as few changes, the earlier plans of the
  list); a policy would see one target per state, the same over wide yaw intervals. This is the
  choice `01_collect_demos.py --steady-plans` makes (ScriptedExpert.steady_plans).

    python tests/sweep_expert_plans.py --objects Screwdriver --yaws 72 --out results/expert_plans   # 10.5 min
    python tests/sweep_expert_plans.py --objects Pan --yaws 36 --out results/expert_plans           # 11 min
    python tests/sweep_expert_plans.py --objects Screwdriver Pan --replot --out results/expert_plans   # the figures again
    python tests/sweep_expert_plans.py --objects Screwdriver --yaws 36 --xy 0.01 -0.01   # at a demo's placement jitter

Writes <out>/<folder>.json (yaws, plans, the lift map, both choices and their switch counts) and
<out>/<folder>.png (the map: a row per plan, a column per yaw, both choices drawn over it).
A diagnosis tool, not a test: the whole map, where 01 --steady-plans sweeps pinch 0 alone first.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def sweep(name: str, yaws_deg: np.ndarray, menu, xy, seed: int) -> np.ndarray:
    """Y x P: does plan p lift the object placed at yaw i (and xy)? (ScriptedExpert.sweep_plans)"""
    env = C.make_env(name, render=False, seed=seed)
    expert = C.ScriptedExpert(env, np.random.default_rng(seed), noise=False)
    lifts = expert.sweep_plans(yaws_deg, menu, xy, bar_desc=C.display_name(env.geometry.folder))
    env.close()
    return lifts


def draw(path: Path, title: str, yaws_deg, plans, lifts, rehearsal, steady) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 0.45 * len(plans) + 2.0))
    step = yaws_deg[1] - yaws_deg[0] if len(yaws_deg) > 1 else 360.0
    ax.imshow(lifts.T, aspect="auto", cmap="RdYlGn", vmin=-0.4, vmax=1.4, interpolation="nearest",
              extent=(yaws_deg[0] - step / 2, yaws_deg[-1] + step / 2, len(plans) - 0.5, -0.5))
    for choice, style, label in ((rehearsal, dict(marker="o", color="black", s=18), "rehearsal's order"),
                                 (steady, dict(marker="x", color="blue", s=28), "fewest switches")):
        m = choice >= 0
        ax.scatter(yaws_deg[m], choice[m], label=f"{label}: {C.plan_switches(choice)} switches", **style)
    ax.set_yticks(range(len(plans)), [p[0] for p in plans])
    ax.set_xlabel("object yaw (deg)")
    ax.set_title(title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2, fontsize=8, frameon=False)
    fig.tight_layout()
    C.save_figure_atomic(fig, path)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", nargs="+", default=["Screwdriver"], help="paper names or GSO folders")
    p.add_argument("--yaws", type=int, default=72, help="yaws evenly over 360 deg")
    p.add_argument("--pinches", type=int, default=3, help="ranked pinches tried as the object lies (01 tries 3)")
    p.add_argument("--turn-pinches", type=int, default=1, help="ranked pinches tried after each turn")
    p.add_argument("--xy", type=float, nargs=2, default=(0.0, 0.0), help="the object's placement offset (m)")
    p.add_argument("--seed", type=int, default=0, help="env seed")
    p.add_argument("--out", type=Path, default=Path("results/expert_plans"), help="output folder")
    p.add_argument("--replot", action="store_true", help="simulate nothing: the choices and figures again from <out>/<folder>.json")
    args = p.parse_args()

    yaws_deg = np.arange(args.yaws) * 360.0 / args.yaws
    plans = C.plan_menu(args.pinches, args.turn_pinches)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.objects:
        folder = C.resolve_object(name).name
        t0, stem = time.time(), args.out / folder
        if args.replot:
            if not stem.with_suffix(".json").exists():
                raise C.DVKError(f"{stem}.json does not exist; run this tool without --replot first")
            saved = C.load_json(stem.with_suffix(".json"), "python tests/sweep_expert_plans.py")
            yaws_deg, args.xy, lifts = np.array(saved["yaws_deg"]), saved["xy"], np.array(saved["lifts"], bool)
            plans = [(q, None, None) for q in saved["plans"]]
            seconds = saved["seconds"]                   # the sweep's time, not the replot's
        else:
            lifts = sweep(name, yaws_deg, plans, tuple(args.xy), args.seed)
            seconds = round(time.time() - t0, 1)
        rehearsal = C.first_that_lifts(lifts)
        steady, n_steady = C.fewest_switches(lifts)
        C.save_json_atomic(stem.with_suffix(".json"), dict(
            name=C.display_name(folder), yaws_deg=yaws_deg.tolist(), xy=list(args.xy), plans=[q[0] for q in plans],
            lifts=lifts.astype(int).tolist(), rehearsal_choice=rehearsal.tolist(), rehearsal_switches=C.plan_switches(rehearsal),
            steady_choice=steady.tolist(), steady_switches=n_steady, seconds=seconds))
        draw(stem.with_suffix(".png"), f"{C.display_name(folder)}: which plan lifts (green), xy {tuple(args.xy)}",
             yaws_deg, plans, lifts, rehearsal, steady)
        none = [float(y) for y, r in zip(yaws_deg, lifts) if not r.any()]
        per_plan = ", ".join(f"{q[0]} {int(c)}" for q, c in zip(plans, lifts.sum(0)))
        print(f"{C.display_name(folder)}: some plan lifts at {len(yaws_deg) - len(none)}/{len(yaws_deg)} yaws "
              f"(none at {none}); per plan: {per_plan}; the rehearsal's order switches {C.plan_switches(rehearsal)} times, "
              f"the fewest possible {n_steady} ({seconds:.0f} s) -> {stem}.json, .png", flush=True)


if __name__ == "__main__":
    C.run_main(main)
