"""Benchmark of the closed-loop harness (issue 4): env steps/s of evaluation on one object for

    one       one env at a time, in process
    inproc    E envs in lockstep, in process: one batched ViT call, then the envs step one by one
    workers   E envs in lockstep, each in a worker process (05 --workers): they step in parallel
    pipeline  workers, two halves alternating (05 --workers --pipeline): one half's ViT call
              overlaps the other half's physics and rendering
    envs      workers in lockstep with a policy that holds still (no ViT): the env-only bound

and the ViT-only bound (steps/s if the envs cost nothing, from the encoder's own time). The policy
is the DVK policy with the real ViT, random references and an untrained MLP (tests/test_workers.py
dvk_policy): speed does not depend on the weights, and an untrained policy never lifts, so every
rollout runs the whole horizon. Modes alternate per repeat; medians are reported with the load
average (run it on an idle machine). Writes results/bench_lockstep.json.

    python tests/bench_lockstep.py                                  # Mug D, 224 px camera, ViT 224 and 112
    python tests/bench_lockstep.py --vit-sizes 112 --repeats 1 --modes one pipeline
"""
import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
if "DVK_ASSETS" not in os.environ and (ROOT.parent / "shared" / "gso").is_dir():
    os.environ["DVK_ASSETS"] = str(ROOT.parent / "shared" / "gso")
MODES = ("one", "inproc", "workers", "pipeline", "envs")


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="Mug D", help="object to roll out")
    p.add_argument("--camera-size", type=int, default=224, help="camera image side (px), as the cpu/paper presets")
    p.add_argument("--envs", type=int, default=8, help="E: envs in lockstep (inproc, workers, pipeline)")
    p.add_argument("--horizon", type=int, default=40, help="steps per rollout")
    p.add_argument("--vit-sizes", type=int, nargs="+", default=[224, 112], help="ViT input sizes (multiples of 14)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES[:4]), help="which harnesses to time "
                   "(envs: the env-only bound, workers stepping without the ViT)")
    p.add_argument("--repeats", type=int, default=2, help="measurements per mode (interleaved); medians reported")
    p.add_argument("--nice", type=int, default=10, help="niceness of the env workers (common.WORKER_NICE: the ViT "
                   "keeps its core)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the main process (05's default: 1)")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "bench_lockstep.json", help="JSON output")
    return p.parse_args()


def main():
    a = parse_args()
    import torch

    import common as C
    from test_workers import StandStill, dvk_policy

    torch.set_num_threads(a.threads)
    C.seed_everything(0)
    yaws, load0 = C.even_yaws(a.envs), os.getloadavg()
    print(f"{a.object}: camera {a.camera_size} px, E={a.envs}, horizon {a.horizon}, main threads {a.threads}, "
          f"{os.cpu_count()} CPUs, load {load0[0]:.2f}", flush=True)
    t = time.perf_counter()
    local = [C.make_env(a.object, a.camera_size, seed=i) for i in range(a.envs)]
    setup = {"inproc_make_env_s": round(time.perf_counter() - t, 1)}
    t = time.perf_counter()
    with C.start_env_workers(a.object, a.camera_size, a.envs, nice=a.nice) as workers:
        setup["workers_start_s"] = round(time.perf_counter() - t, 1)
        runs = []
        for vit in a.vit_sizes:
            policy = dvk_policy(vit)
            enc = policy.vit
            C.run_lockstep(local, policy, yaws, 2), C.run_lockstep(local[:1], policy, yaws[:1], 2)   # warm-up
            for rep in range(a.repeats):
                for mode in a.modes:
                    envs = local[:1] if mode == "one" else local if mode == "inproc" else workers
                    s0, t = enc.seconds, time.perf_counter()
                    rs = C.run_lockstep(envs, StandStill() if mode == "envs" else policy, yaws, a.horizon,
                                        pipeline=mode == "pipeline")
                    wall, steps = time.perf_counter() - t, sum(r.steps for r in rs)
                    assert not any(r.error for r in rs), [r.error for r in rs]
                    vit_s = enc.seconds - s0                      # 0 for the envs-only mode
                    runs.append(dict(vit_size=vit, mode=mode, steps_per_s=steps / wall,
                                     vit_only_steps_per_s=steps / vit_s if vit_s else float("inf"),
                                     load1=os.getloadavg()[0]))
                    print(f"  vit {vit} [{rep}] {mode:8s}: {steps} steps in {wall:6.1f} s = {steps / wall:5.2f} steps/s "
                          f"(ViT alone {runs[-1]['vit_only_steps_per_s']:.1f})", flush=True)
    for e in local:
        e.close()

    summary = {}
    for vit in a.vit_sizes:
        med = {m: {k: statistics.median(r[k] for r in runs if r["vit_size"] == vit and r["mode"] == m)
                   for k in ("steps_per_s", "vit_only_steps_per_s", "load1")} for m in a.modes}
        summary[str(vit)] = {m: {**{k: round(v, 2) for k, v in d.items()},
                                 **({"speedup_vs_one": round(d["steps_per_s"] / med["one"]["steps_per_s"], 2)}
                                    if "one" in med else {})} for m, d in med.items()}
    print("\n| ViT input | " + " | ".join(a.modes) + " |\n|---|" + "---|" * len(a.modes))
    for vit, d in summary.items():
        print(f"| {vit} | " + " | ".join(f"{d[m]['steps_per_s']:.1f} ({d[m].get('speedup_vs_one', 1):.2f}x, "
                                         f"ViT alone {d[m]['vit_only_steps_per_s']:.1f})" for m in a.modes) + " |")
    C.save_json_atomic(C.ensure_writable_dir(a.out.parent) / a.out.name,
                       dict(args={k: str(v) for k, v in vars(a).items()}, setup=setup, summary=summary, runs=runs))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
