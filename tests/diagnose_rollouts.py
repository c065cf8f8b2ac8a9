"""Where a trained policy fails: per yaw, the expert's plan (pinch kind, its rank, a turn first) beside
the policy's rollout (lifted or not, when it closed, how far from the expert's grasp point, split into x,
y (the closing axis) and z; a rollout that never closes gives its nearest approach instead: whether the hand
got there and did not close, or never got there), and what the hand does at its close (close_dynamics:
still descending or at rest, how long it waits before rising, the fingers' gap then and at the end, whether it reopens),
beside the expert's own rollout at the same placement.

    python tests/diagnose_rollouts.py runs/inter_state-mlp_s0/policy.pt --objects "Mug D" Pan Screwdriver --rollouts 20
    python tests/diagnose_rollouts.py runs/inter_state-mlp_s0/policy.pt --objects "Mug D" --yaw-noise 19
    python tests/diagnose_rollouts.py runs/inter_dvk-mlp_s0/policy.pt --objects "Mug D" --rollouts 10 --demos demos
    python tests/diagnose_rollouts.py runs/inter_dvk-mlp_s{0,1,2,3,4}/policy.pt --objects Pan --rollouts 10   # 5 seeds
    python tests/diagnose_rollouts.py runs/inter_state-mlp_s0/policy.pt --objects Screwdriver --rollouts 10 --trace 5
    python tests/diagnose_rollouts.py runs/inter_state-mlp_s0/policy.pt --objects Screwdriver --steady-plans 36 --trace 5

--steady-plans [YAWS] makes the expert choose as `01 --steady-plans` did (the same sweep first: minutes
on the screwdriver), for policies trained on such demos; without it the expert's plan is the rehearsal's.

--trace K prints, after each rollout, every K-th step of the expert's and the policy's hand, grip command and
the object's yaw side by side: where a turn or an approach parts from the expert's.

At the end the misses are summed up per object over every policy given (miss_summary): the lifts, the
misses that closed and those that never closed, each with the median offset of the hand from the
expert's grasp point along x, y (the closing axis) and z, and the medians at the close of the lifts, of the
misses that closed and of the expert (the first policy's placements), and the lifts by what became of
the object's yaw (turn_outcome): left as it lay or turned by the policy where the expert pinched it
so; where the expert turned it first, the policy's turn came off (within 10 deg of the expert's), went
part way, did not turn it, or went elsewhere.

--yaw-noise / --xy-noise (state-mlp only) give the policy the object's pose misread by a fixed error per
rollout, drawn from a normal of that std (deg, mm; per rollout, as a keypoint reading is wrong at a
given view rather than from step to step): how well the pose must be read for BC to lift, to set
beside what the keypoints carry (tests/probe_keypoints.py).

--pose-probe FEATURES DEMOS (state-mlp only) gives the policy the pose read from the rollout's first frame:
a PoseProbe (tests/probe_keypoints.py) fitted from the keypoints K(I) of the first 10 frames of every
training demo (stage 02's keys in FEATURES, stage 03's FEATURES/references.npz) to the object's pose
(yaw, xy; DEMOS' object_pose) and to which training object it is, applied live to K(I_0) of the
rendered first frame (the ViT, grid and dtype of stage 02). A pose bottleneck: is what K(I_0) carries
enough for State-MLP's head, i.e. is DVK-MLP's gap the mapping from 100 keypoint numbers to actions?
Pose labels are used to fit the probe only (a diagnosis, not a method).

--demos FOLDER rolls out at the yaws and xy placements of each object's first --rollouts demos
instead: states the policy was trained on. A miss there is the fit's or the closed loop's; a miss
only at 05's yaws, between the demos', is the policy's failure to interpolate. With --centre the
demos' yaws but the object at the centre, as 05 places it: the same yaw, moved by the demo's xy
jitter (up to 1 cm).

A diagnosis tool, not a test: state-mlp runs without a camera; vision policies render at the
policy's camera size. Yaws as 05_evaluate.py's (0, 360/R, ...).
"""
import argparse
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def rollout(env, act, yaw, start=None, xy=(0.0, 0.0)):
    """One episode: per step the eef position, the grip command, the fingers' gap (m) and the
    object's yaw (deg); success."""
    env.set_next_placement(math.radians(yaw), xy)
    obs = env.reset()
    if start:
        start()
    eef, grip, gap, turned = [], [], [], []
    for _ in range(C.HORIZON):
        a = act(obs)
        eef.append(obs["robot0_eef_pos"].copy()), grip.append(float(a[3]))
        gap.append(float(obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1]))
        turned.append(math.degrees(C.yaw_of(env.object_pose()[1])) % 360)
        obs, *_ = env.step(a)
        if env._check_success():
            break
    return bool(env._check_success()), np.array(eef), np.array(grip), np.array(gap), np.array(turned)


def trace_lines(expert, policy, every: int) -> list[str]:
    """--trace: every `every` steps, the expert's and the policy's hand (mm), grip command and the
    object's yaw (deg) side by side; each side a (eef T x 3, grip T, yaw T) of its rollout, and a
    rollout that ended early (lifted) is blank after its last step."""
    def side(run, t):
        eef, grip, yaw = run
        if t >= len(grip):
            return f"{'':33s}"
        x, y, z = 1000 * eef[t]
        return f"{x:+5.0f} {y:+5.0f} {z:5.0f} {grip[t]:+4.1f} {yaw[t]:5.0f}   "
    lines = [f"{'step':>6s}   {'expert: hand x y z (mm), grip, yaw':33s} | policy: hand x y z (mm), grip, yaw"]
    for t in range(0, max(len(expert[1]), len(policy[1])), every):
        lines.append(f"{t:6d}   {side(expert, t)} | {side(policy, t)}")
    return lines


def first_close(grip) -> int | None:
    """The first step whose grip command closes (> 0.5), None if none does."""
    return int(np.argmax(grip > 0.5)) if (grip > 0.5).any() else None


SLIPPED_MM = 5.0   # fingers this close at the end held nothing: the wall slipped out (or was never between them)


def close_dynamics(eef, grip, gap, close) -> dict | None:
    """What the hand does at and after its close (None if it never closed), in mm and steps:
    descent  the hand's z velocity over the step into the close (-: still going down)
    wait     steps from the close until the hand is 5 mm above its height there (None: it never rose)
    at_rise  the fingers' gap when it rises (the expert rises once they have stopped closing, on the wall)
    final    their gap at the end (below SLIPPED_MM: nothing between them, the wall slipped out)
    reopen   whether the grip command opens again (<= 0.5) after the close"""
    if close is None:
        return None
    z = eef[close:, 2]
    risen = np.nonzero(z > z[0] + 0.005)[0]
    wait = int(risen[0]) if len(risen) else None
    return dict(descent=1000 * float(eef[close, 2] - eef[max(close - 1, 0), 2]), wait=wait,
                at_rise=1000 * float(gap[close + wait]) if wait is not None else None,
                final=1000 * float(gap[-1]), reopen=bool((grip[close:] <= 0.5).any()))


def dynamics_text(d: dict | None) -> str:
    """One rollout's close_dynamics as a short clause."""
    if d is None:
        return ""
    rise = (f"rises after {d['wait']} steps, fingers at {d['at_rise']:.0f} mm" if d["wait"] is not None
            else "never rises")
    return (f"; at the close z {d['descent']:+.1f} mm/step, {rise}, at the end {d['final']:.0f} mm"
            + (", reopens" if d["reopen"] else ""))


def hand_offset(eef, target, close) -> tuple[int, np.ndarray]:
    """The hand minus the expert's grasp point (mm, world x y z) at the close, or, for a rollout that
    never closed, at its nearest approach; and that step."""
    step = close if close is not None else int(np.argmin(np.linalg.norm(eef - target, axis=1)))
    return step, 1000 * (eef[step] - target)


def hand_to_target(eef, target, close) -> str:
    """Where the hand was against the expert's grasp point: at the close, or (never closed) at its nearest.

    Splits the miss into x (along the pads' width: on a rim or a handle the pinch slides along the wall
    and still holds), y (the closing axis: the fingers close along world y, the gripper cannot turn; off
    by more than about half the opening, one finger lands on the wall) and z (+: above the point, the
    descent stopped short or the close came early; the expert closes within 4 mm of its point)."""
    step, d = hand_offset(eef, target, close)
    where = f"{np.linalg.norm(d):.0f} mm from the expert's point (x {d[0]:+.0f}, y {d[1]:+.0f}, z {d[2]:+.0f})"
    return f", {where}" if close is not None else f"; nearest at step {step}, {where}"


def miss_summary(outcomes, expert=()) -> list[str]:
    """Per object (and all) over every policy rolled out: [(object, lifted, closed, offset mm[, dynamics])]
    -> lines with the lifts and, for the lifts, the misses that closed and those that never closed, the
    median |x|, |y| and z of the hand against the expert's point (at the close; at the nearest approach
    for a miss that never closed): whether the misses aim wrong or get there and do not close. Where the
    outcomes carry close_dynamics, a line per object with the medians at the close of the lifts and of
    the misses that closed, and of the expert's own rollouts at the same placements (expert: its
    close_dynamics, [(object, dynamics)])."""
    def medians(ds):
        d = np.array(ds).reshape(-1, 3)
        return (f"median |x| {np.median(np.abs(d[:, 0])):.0f}, |y| {np.median(np.abs(d[:, 1])):.0f}, "
                f"z {np.median(d[:, 2]):+.0f} mm") if len(d) else "-"

    def at_close(label, ds):
        ds = [d for d in ds if d is not None]
        if not ds:
            return f"{label} -"
        rose = [d for d in ds if d["wait"] is not None]
        return (f"{label} ({len(ds)}): z {np.median([d['descent'] for d in ds]):+.1f} mm/step, "
                f"{len(ds) - len(rose)} never rise, "
                + (f"the rest after {np.median([d['wait'] for d in rose]):.0f} steps with the fingers at "
                   f"{np.median([d['at_rise'] for d in rose]):.0f} mm, " if rose else "")
                + f"{sum(d['final'] < SLIPPED_MM for d in rose)} end with nothing between the fingers, "
                f"{sum(d['reopen'] for d in ds)} reopen")
    lines = []
    for name in [*dict.fromkeys(o[0] for o in outcomes), "all"]:
        mine = [o for o in outcomes if name in ("all", o[0])]
        groups = {"lifts": [o for o in mine if o[1]], "misses that closed": [o for o in mine if not o[1] and o[2]],
                  "misses that never closed": [o for o in mine if not o[1] and not o[2]]}
        k, n = len(groups["lifts"]), len(mine)
        lo, hi = C.wilson(k, n)
        parts = [f"{len(g)} {label} ({medians([o[3] for o in g if o[3] is not None])})" for label, g in groups.items()]
        lines.append(f"{name:>12s}: lifts {k}/{n} = {100 * k / n:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}]; " + "; ".join(parts))
        if any(len(o) > 4 for o in mine):
            mine_expert = [d for e, d in expert if name in ("all", e)]
            lines.append(f"{'':>12s}  at the close (medians): " + "; ".join(
                [at_close(label, [o[4] for o in groups[label]]) for label in ("lifts", "misses that closed")]
                + ([at_close("the expert", mine_expert)] if mine_expert else [])))
    return lines


TURN_CAME_OFF_DEG = 10.0    # a policy's turn "came off" when it leaves the object within this of the expert's yaw


def turn_outcome(start_yaw: float, expert_turned: bool, expert_end: float, policy_end: float) -> str:
    """What became of the object's yaw in a policy's rollout (deg), against the expert's at the same
    placement: where the expert pinched the object as it lay, whether the policy left it so; where the
    expert turned it first, whether the policy's turn came off (within TURN_CAME_OFF_DEG of the
    expert's end yaw), went part way (the same sense, less far), did not turn it, or went elsewhere."""
    def diff(a, b):
        return (a - b + 180.0) % 360.0 - 180.0
    turned, wanted = diff(policy_end, start_yaw), diff(expert_end, start_yaw)
    if not expert_turned:
        return "pinch yaw, not turned" if abs(turned) < 5.0 else "pinch yaw, turned by the policy"
    if abs(diff(policy_end, expert_end)) <= TURN_CAME_OFF_DEG:
        return "turn yaw, the turn came off"
    if abs(turned) < 5.0:
        return "turn yaw, not turned"
    if turned * wanted > 0 and abs(turned) < abs(wanted):
        return "turn yaw, turned part way"
    return "turn yaw, turned the wrong way or too far"


def turn_summary(outcomes) -> list[str]:
    """Per object over every policy: the lifts within each turn_outcome (the outcomes' 6th field)."""
    lines = []
    for name in dict.fromkeys(o[0] for o in outcomes if len(o) > 5):
        mine = [o for o in outcomes if o[0] == name and len(o) > 5]
        counts = {}
        for o in mine:
            counts.setdefault(o[5], []).append(o[1])
        lines.append(f"{name:>12s}: lifts by what became of the object's yaw: " + "; ".join(
            f"{label} {sum(oks)}/{len(oks)}" for label, oks in sorted(counts.items())))
    return lines


class MisreadPose:
    """The env as state-mlp reads it, with the object's yaw off by d_yaw (rad) and its xy by d_xy (m)."""

    def __init__(self, env, d_yaw: float, d_xy, folder: str | None = None):
        self.env, self.d_yaw, self.d_xy = env, d_yaw, np.asarray(d_xy)
        if folder is not None:                                   # which object the policy's one-hot says
            self.geometry = SimpleNamespace(folder=folder)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def object_pose(self):
        pos, quat = self.env.object_pose()                       # xyz, wxyz
        c, s = math.cos(self.d_yaw / 2), math.sin(self.d_yaw / 2)
        w, x, y, z = quat                                        # q_z(d_yaw) * q: yaw + d_yaw
        turned = np.array([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w])
        return pos + np.r_[self.d_xy, 0.0], turned


class FirstFrameProbe:
    """The pose bottleneck of --pose-probe: K(I_0) of a rollout's first frame -> the probe's pose and object."""

    def __init__(self, features: Path, demos: Path, folders):
        from probe_keypoints import PoseProbe, probed_frames
        refs = C.load_npz(features / "references.npz", "03_cluster_references.py", require=("reference_features",))["reference_features"]
        kp, pose, labels = [], [], []
        for c, folder in enumerate(folders):
            f = C.load_npz(features / f"{folder}.npz", "02_extract_features.py", require=("keys", "episode_starts"))
            rows = probed_frames(f["episode_starts"])                                  # frames 0-9 of every demo
            kp.append(C.keypoints_from_keys(f["keys"][C.feature_rows(f, rows)], refs).flatten(1).numpy())   # E*10 x 2m
            pose.append(C.object_state(C.load_demos(demos, folder)["object_pose"][rows], folder, [folder])[:, :4].numpy())
            labels.append(np.full(len(rows), c))
        self.folders, self.camera, self.image_size = list(folders), str(f["camera"]), int(f["demo_image_size"])
        self.net = PoseProbe(np.concatenate(kp), np.concatenate(pose), np.concatenate(labels), len(folders))
        self.vit = C.ViTStateEncoder("dvk", str(f["backbone"]), refs, int(f["image_size"]),
                                     dtype=C.MATMUL_DTYPES[str(f["dtype"])])
        print(f"pose probe: fitted on K(I) of {sum(map(len, kp))} first frames of {', '.join(folders)}", flush=True)

    def misreading(self, env, yaw, xy):
        """Reset env to the placement, read its first frame: (d_yaw rad, d_xy m, the object it reads)."""
        env.set_next_placement(math.radians(yaw), xy)
        obs = env.reset()
        state, _ = self.vit(C.image_from_obs(obs)[None])                                 # 1 x 2m
        pose, which = self.net(state.numpy())                                            # 1 x 4, 1
        sin, cos, x, y = pose[0]
        true = C.object_state(np.concatenate(env.object_pose())[None], "", [])[0].numpy()   # sin, cos, x, y
        d_yaw = float(np.angle(np.exp(1j * (math.atan2(sin, cos) - math.atan2(true[0], true[1])))))
        return d_yaw, np.array([x, y]) - true[2:], self.folders[int(which[0])]


def placements(name: str, n: int, demos: Path | None = None, centre: bool = False) -> list:
    """(yaw deg, xy m) of each rollout: 05's n even yaws at the centre, or the yaws and xy of the
    object's first n demos in the folder `demos` (with centre: their yaws, at the centre)."""
    if demos is None:
        return [(yaw, (0.0, 0.0)) for yaw in C.even_yaws(n)]
    demo = C.load_demos(demos, name)
    return [(math.degrees(y) % 360, (0.0, 0.0) if centre else tuple(xy)) for y, xy in zip(demo["yaw"][:n], demo["xy"])]


STEADY_CHOICES = {}                   # (object, yaws) -> ScriptedExpert.steady: one sweep for all policies


def expert_for(env, steady_yaws: int = 0, bar_desc: str | None = None) -> "C.ScriptedExpert":
    """The expert without noise; with steady_yaws, choosing as 01 --steady-plans did (its sweep over
    that many even yaws first, once per object), so its plan is the one steady-plan demos show."""
    expert = C.ScriptedExpert(env, np.random.default_rng(0), noise=False)
    if steady_yaws:
        key = (env.object_name, steady_yaws)
        if key not in STEADY_CHOICES:
            expert.steady_plans(steady_yaws, bar_desc=bar_desc)
            STEADY_CHOICES[key] = expert.steady
        expert.steady = STEADY_CHOICES[key]
    return expert


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("policy", type=Path, nargs="+", help="policy.pt files of 04_train_bc.py (e.g. one per seed): "
                   "each rolled out in turn, the misses summed up over all at the end")
    p.add_argument("--objects", nargs="+", required=True, help="objects to roll out")
    p.add_argument("--rollouts", type=int, default=20, help="yaws per object, evenly over 360 deg")
    p.add_argument("--yaw-noise", type=float, default=0.0, help="state-mlp: std (deg) of a per-rollout error in the yaw it reads")
    p.add_argument("--xy-noise", type=float, default=0.0, help="state-mlp: std (mm) of a per-rollout error in the xy it reads")
    p.add_argument("--seed", type=int, default=0, help="seed of the misreadings and of the pose probe's fit")
    p.add_argument("--pose-probe", nargs=2, type=Path, metavar=("FEATURES", "DEMOS"), help="state-mlp: read the pose "
                   "from the first frame's keypoints by a probe fitted on these stage-02 features and stage-01 demos")
    p.add_argument("--demos", type=Path, help="roll out at the yaws and xy of each object's first --rollouts demos "
                   "in this stage-01 folder (training states) instead of 05's even yaws")
    p.add_argument("--centre", action="store_true", help="with --demos: the demos' yaws, but the object at the "
                   "centre as 05 places it (the xy the demos jittered by up to 1 cm set to 0)")
    p.add_argument("--steady-plans", type=int, nargs="?", const=C.STEADY_YAWS, default=0, metavar="YAWS",
                   help="the expert plans as 01 --steady-plans did (its sweep over YAWS even yaws first, default "
                   f"{C.STEADY_YAWS}), so its plan is the one the policy's steady-plan demos show, not the rehearsal's")
    p.add_argument("--trace", type=int, default=0, metavar="K", help="after each rollout, every K steps the expert's "
                   "and the policy's hand, grip and the object's yaw side by side (e.g. a turn that does not come off)")
    args = p.parse_args()
    torch.set_num_threads(1)
    outcomes, expert = [], []
    for path in args.policy:
        if len(args.policy) > 1:
            print(f"--- {path}", flush=True)
        diagnose(path, args, outcomes, expert if path == args.policy[0] else [])
    print(f"--- over {len(args.policy)} {'policies' if len(args.policy) > 1 else 'policy'}")
    print("\n".join(miss_summary(outcomes, expert) + turn_summary(outcomes)))


def diagnose(path: Path, args, outcomes: list, expert_outcomes: list) -> None:
    """One policy at every placement of every object: a line per rollout, the lifts per object; each
    rollout's (object, lifted, closed, hand offset, close_dynamics) appended to outcomes, and the
    expert's (object, close_dynamics) at the same placements to expert_outcomes."""
    model, meta = C.load_policy(path, "04_train_bc.py")
    vision = model.spec["encoder"] not in C.PRIVILEGED_STATES
    if vision and (args.yaw_noise or args.xy_noise or args.pose_probe):
        raise C.DVKError("--yaw-noise / --xy-noise / --pose-probe misread the privileged state: pass a state-mlp policy.pt")
    if args.centre and not args.demos:
        raise C.DVKError("--centre moves the demos' placements to the centre: pass --demos FOLDER too")
    if args.pose_probe and (args.yaw_noise or args.xy_noise):
        raise C.DVKError("--pose-probe reads the pose from the first frame; drop --yaw-noise / --xy-noise")
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)                                  # the probe's weights and minibatches
    probe = FirstFrameProbe(*args.pose_probe, meta["train_objects"]) if args.pose_probe else None
    misread_any = bool(args.yaw_noise or args.xy_noise or probe)
    lifted = {}
    for name in args.objects:
        env = (C.make_env(name, probe.image_size, render=True, camera=probe.camera) if probe else
               C.make_env(name, meta["camera_image_size"] if vision else 64, render=vision, camera=C.recorded_camera(meta)))
        expert = expert_for(env, args.steady_plans, bar_desc=f"{name} plan sweep")
        policy = C.make_live_policy(model, meta)
        for yaw, xy in placements(name, args.rollouts, args.demos, args.centre):
            plan, _ = expert.plan(math.radians(yaw), xy)
            how = "no pinch lifts" if plan is None else (f"{plan.grasp.kind if plan.grasp else '?'} #{plan.candidate_index + 1}"
                                                         + (f", turned {math.degrees(plan.turn):+.0f} deg first" if plan.turn else ""))
            target = None
            if plan is not None:
                _, e_eef, e_grip, e_gap, e_yaw = rollout(env, expert.act, yaw, lambda: expert.start(plan), xy)
                target = expert.target.copy()
                expert_outcomes.append((name, close_dynamics(e_eef, e_grip, e_gap, first_close(e_grip))))
            d_yaw, d_xy = rng.normal(0, math.radians(args.yaw_noise)), rng.normal(0, args.xy_noise / 1000, 2)
            read_as = probe.misreading(env, yaw, xy) if probe else (d_yaw, d_xy, None)
            d_yaw, d_xy = read_as[:2]
            policy.reset(0, MisreadPose(env, *read_as) if misread_any else env, yaw)
            ok, eef, grip, gap, obj_yaw = rollout(env, lambda o: policy.act([o], [0])[0][0], yaw, xy=xy)
            lifted.setdefault(name, []).append(ok)
            close = first_close(grip)
            dynamics = close_dynamics(eef, grip, gap, close)
            miss = f"closed at step {close}" if close is not None else "never closed"
            if target is not None:
                miss += hand_to_target(eef, target, close)
            miss += dynamics_text(dynamics)
            outcomes.append((name, ok, close is not None, hand_offset(eef, target, close)[1] if target is not None else None,
                             dynamics) + ((turn_outcome(yaw, bool(plan.turn), e_yaw[-1], obj_yaw[-1]),) if plan is not None else ()))
            misread = (f" (read yaw {math.degrees(d_yaw):+5.1f} deg, xy {1000 * d_xy[0]:+4.1f} {1000 * d_xy[1]:+4.1f} mm off"
                       + (f", as {C.display_name(read_as[2])}" if probe else "") + ")" if misread_any else "")
            print(f"{name:>12s} yaw {yaw:5.1f}: expert {how:32s} | policy {'lifts ' if ok else 'FAILS '} {miss}{misread}", flush=True)
            if args.trace and plan is not None:
                print("\n".join(trace_lines((e_eef, e_grip, e_yaw), (eef, grip, obj_yaw), args.trace)), flush=True)
        env.close()
    for name, oks in [*lifted.items(), ("all", sum(lifted.values(), []))]:
        k, n = sum(oks), len(oks)
        lo, hi = C.wilson(k, n)
        print(f"{name:>12s}: lifts {k}/{n} = {100 * k / n:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}]"
              + (" (pose read by the probe from K(I_0))" if probe else f" (yaw misread std {args.yaw_noise:g} deg, xy {args.xy_noise:g} mm)"))


if __name__ == "__main__":
    C.run_main(main)
