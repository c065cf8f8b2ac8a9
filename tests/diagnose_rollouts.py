"""Where a trained policy fails: per yaw, the expert's plan (pinch kind, its rank, a turn first) beside
the policy's rollout (lifted or not, when it closed, how far from the expert's grasp point).

    python tests/diagnose_rollouts.py runs/inter_state-mlp_s0/policy.pt --objects "Mug D" Pan Screwdriver --rollouts 20

A diagnosis tool, not a test: state-mlp runs without a camera; vision policies render at the
policy's camera size. Yaws as 05_evaluate.py's (0, 360/R, ...).
"""
import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def rollout(env, act, yaw, start=None):
    """One episode: per step the eef position and the grip command; success and steps."""
    env.set_next_placement(math.radians(yaw))
    obs = env.reset()
    if start:
        start()
    eef, grip = [], []
    for _ in range(C.HORIZON):
        a = act(obs)
        eef.append(obs["robot0_eef_pos"].copy()), grip.append(float(a[3]))
        obs, *_ = env.step(a)
        if env._check_success():
            return True, np.array(eef), np.array(grip)
    return False, np.array(eef), np.array(grip)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("policy", type=Path, help="a policy.pt of 04_train_bc.py")
    p.add_argument("--objects", nargs="+", required=True, help="objects to roll out")
    p.add_argument("--rollouts", type=int, default=20, help="yaws per object, evenly over 360 deg")
    args = p.parse_args()
    torch.set_num_threads(1)
    model, meta = C.load_policy(args.policy, "04_train_bc.py")
    vision = model.spec["encoder"] not in C.PRIVILEGED_STATES
    for name in args.objects:
        env = C.make_env(name, meta["camera_image_size"] if vision else 64, render=vision, camera=C.recorded_camera(meta))
        expert = C.ScriptedExpert(env, np.random.default_rng(0), noise=False)
        policy = C.make_live_policy(model, meta)
        for yaw in C.even_yaws(args.rollouts):
            plan, _ = expert.plan(math.radians(yaw))
            how = "no pinch lifts" if plan is None else (f"{plan.grasp.kind if plan.grasp else '?'} #{plan.candidate_index + 1}"
                                                         + (f", turned {math.degrees(plan.turn):+.0f} deg first" if plan.turn else ""))
            target = None
            if plan is not None:
                rollout(env, expert.act, yaw, lambda: expert.start(plan))
                target = expert.target.copy()
            policy.reset(0, env, yaw)
            ok, eef, grip = rollout(env, lambda o: policy.act([o], [0])[0][0], yaw)
            close = int(np.argmax(grip > 0.5)) if (grip > 0.5).any() else None
            miss = ("never closed" if close is None else
                    f"closed at step {close}, {1000 * np.linalg.norm(eef[close] - target):.0f} mm from the expert's point"
                    if target is not None else f"closed at step {close}")
            print(f"{name:>12s} yaw {yaw:5.1f}: expert {how:32s} | policy {'lifts ' if ok else 'FAILS '} {miss}", flush=True)
        env.close()


if __name__ == "__main__":
    C.run_main(main)
