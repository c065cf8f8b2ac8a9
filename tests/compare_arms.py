"""Matched-seed gaps between runs of one method under different recipes (05's results JSONs): per arm,
the lifts per seed and object, the total with its Wilson interval, and the gap to a base arm over
the seeds both ran, with Newcombe's interval (a gap is a lead only where it excludes 0).

    python tests/compare_arms.py results/comparison60_first0/inter_dvk-mlp.json results/comparison60_first0_wd0.1/inter_dvk-mlp.json
    python tests/compare_arms.py BASE.json ARM.json --seeds 3 4            # the seeds added later, alone
    python tests/compare_arms.py BASE.json+BASE_s34.json ARM.json+ARM_s34.json   # seeds 0-2 and 3-4 pooled
    python tests/compare_arms.py BASE.json ENSEMBLE.json     # 05 --ensemble: the one policy against its members

An arm run with 05 --ensemble (one policy averaging seeds, filed under the first) is compared with
the base's rollouts of its member seeds pooled, over all its yaws and over the base's yaws alone.

05 --merge compares methods within one results folder; the arms of one method (04 flags) live in
folders of their own, hence this tool. A diagnosis tool, not a test.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def results(path: Path) -> list[dict]:
    return [C.load_json(Path(part), C.rerun_05(Path(part))) for part in str(path).split("+")]


def lifts(path: Path, yaws: set | None = None) -> dict:
    """{seed: {object name: (lifts, rollouts)}} of a 05 results JSON, or of several joined by '+' (one
    arm's seeds evaluated into separate folders, e.g. seeds 3-4 added later); a seed in two is an error.
    yaws: only the rollouts at these yaws (deg, rounded to 1e-6)."""
    out = {}
    for d in results(path):
        mine = {}
        for e in d["objects"].values():
            for s, rs in e.get("seeds", {}).items():          # an object no seed rolled out has none
                rs = [r for r in rs if yaws is None or round(r["yaw_deg"], 6) in yaws]
                mine.setdefault(int(s), {})[e["name"]] = (sum(bool(r["success"]) for r in rs), len(rs))
        if set(mine) & set(out):
            raise C.DVKError(f"{path}: seed(s) {sorted(set(mine) & set(out))} in more than one of its files; "
                             f"join only files of disjoint seeds")
        out.update(mine)
    return out


def yaws_of(path: Path) -> set:
    return {round(r["yaw_deg"], 6) for d in results(path) for e in d["objects"].values()
            for rs in e.get("seeds", {}).values() for r in rs}


def gap_line(arm, base, arm_seeds, base_seeds, objects) -> str:
    (k, n), (kb, nb) = total(arm, arm_seeds, objects), total(base, base_seeds, objects)
    lo, hi = C.delta_interval(C.Rate(np.array([k / n]), k, n), C.Rate(np.array([kb / nb]), kb, nb))[1:]
    per_object = ", ".join(f"{o} {'/'.join(map(str, total(arm, arm_seeds, [o])))} vs "
                           f"{'/'.join(map(str, total(base, base_seeds, [o])))}" for o in objects)
    return (f"{C.fmt_rate(k, n)} against {C.fmt_rate(kb, nb)}: {100 * (k / n - kb / nb):+.1f} [{lo:+.1f}, {hi:+.1f}]"
            f"\n    per object, arm vs base: {per_object}")


def compare_ensemble(path: Path, base_path: Path, members: list[int]) -> None:
    """05 --ensemble's one policy (filed under its first seed) against the base's member seeds pooled."""
    base, arm = lifts(base_path), lifts(path)
    seeds = sorted(set(members))
    if any(s not in base for s in seeds):
        raise C.DVKError(f"{base_path} lacks member seed(s) {[s for s in seeds if s not in base]} of {path}'s "
                         f"ensemble {members}: roll them out alone in the base (05 --seeds)")
    digests = {s: r["digest"] for d in results(base_path) for e in d["objects"].values()
               for s, r in e.get("policies", {}).items() if int(s) in seeds}
    for d in results(path):
        for e in d["objects"].values():
            for i, dg in enumerate(e.get("policies", {}).get(str(members[0]), {}).get("members", [])):
                if digests.get(str(members[i]), dg) != dg:
                    raise C.DVKError(f"{base_path} rolled out seed {members[i]} as policy {digests[str(members[i])]}, "
                                     f"but {path}'s member {i} is {dg}: compare an ensemble with its own members' runs")
    objects = list(arm[members[0]])
    print(f"{path}: ONE policy averaging seeds {members}, against those seeds alone in {base_path}")
    print(f"  every yaw of each: " + gap_line(arm, base, [members[0]], seeds, objects))
    at = lifts(path, yaws_of(base_path))
    print(f"  the ensemble at the base's yaws only: " + gap_line(at, base, [members[0]], seeds, objects))
    alone, one = by_yaw(base_path, seeds), by_yaw(path, [members[0]])
    for o in objects:                                 # per yaw: how many members lift alone -> the ensemble
        hist = {}
        for y, by_seed in alone.get(o, {}).items():
            if y in one.get(o, {}):
                h = hist.setdefault(sum(by_seed.values()), [0, 0])
                h[0], h[1] = h[0] + 1, h[1] + one[o][y][members[0]]
        print(f"    {o}, yaws where n of the {len(seeds)} members lift alone -> the ensemble's lifts there: "
              + ", ".join(f"n={n}: {k}/{y}" for n, (y, k) in sorted(hist.items())))


def by_yaw(path: Path, seeds) -> dict:
    """{object name: {yaw: {seed: lifted (0/1)}}} of the given seeds' rollouts."""
    out = {}
    for d in results(path):
        for e in d["objects"].values():
            for s, rs in e.get("seeds", {}).items():
                if int(s) in seeds:
                    for r in rs:
                        out.setdefault(e["name"], {}).setdefault(round(r["yaw_deg"], 6), {})[int(s)] = int(bool(r["success"]))
    return out


def total(counts: dict, seeds, objects) -> tuple[int, int]:
    return (sum(counts[s][o][0] for s in seeds for o in objects), sum(counts[s][o][1] for s in seeds for o in objects))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("base", type=Path, help="the base arm's results JSON")
    p.add_argument("arms", type=Path, nargs="+", help="the other arms' results JSONs")
    p.add_argument("--seeds", type=int, nargs="+", help="only these seeds (e.g. the ones added after a first "
                   "look, alone); default: every seed both ran")
    args = p.parse_args()
    base = lifts(args.base)
    for path in args.arms:
        members = results(path)[0].get("ensemble")
        if members and not results(args.base)[0].get("ensemble"):
            compare_ensemble(path, args.base, members)
            continue
        arm = lifts(path)
        seeds = sorted(set(arm) & set(base) & set(args.seeds or arm))
        if not seeds:
            raise C.DVKError(f"{path} and {args.base} share no seed{' of --seeds' if args.seeds else ''}: "
                             f"roll out the same seeds (05 --seeds)")
        objects = list(arm[seeds[0]])                     # matched: the base over the arm's objects only
        missing = [o for o in objects if any(o not in base[s] for s in seeds)]
        if missing:
            raise C.DVKError(f"{args.base} lacks {', '.join(missing)} for seeds {seeds}: roll them out in the base too")
        (k, n), (kb, nb) = total(arm, seeds, objects), total(base, seeds, objects)
        lo, hi = C.delta_interval(C.Rate(np.array([k / n]), k, n), C.Rate(np.array([kb / nb]), kb, nb))[1:]
        per_seed = "; ".join(f"s{s}: " + ", ".join(str(arm[s][o][0]) for o in arm[s]) for s in seeds)
        per_object = ", ".join(f"{o} {sum(arm[s][o][0] for s in seeds)} vs {sum(base[s][o][0] for s in seeds)}"
                               for o in objects)
        print(f"{path}: {C.fmt_rate(k, n)} against {C.fmt_rate(kb, nb)} (seeds {', '.join(map(str, seeds))}): "
              f"{100 * (k / n - kb / nb):+.1f} [{lo:+.1f}, {hi:+.1f}]\n    per seed ({', '.join(arm[seeds[0]])}): {per_seed}\n"
              f"    per object, arm vs base: {per_object}")


if __name__ == "__main__":
    C.run_main(main)
