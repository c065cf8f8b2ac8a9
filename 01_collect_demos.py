"""Stage 01 - expert demonstrations for the grasp-and-lift benchmark (paper Sec. V "Demonstrations").

The paper collects 60 spacemouse demonstrations per training object. Here a privileged scripted
expert (common.ScriptedExpert) plans a top-down pinch from the object's collision geometry alone
(any GSO folder): the object's yaw is drawn uniformly over 360 deg, the expert ranks the pinches
of the whole object by one rule (common.GRASP_RULE: in line with the centre of mass, away from a
handle; on a mug the rim, one finger inside the cup), rehearses them with the camera off until
one lifts the object (turning the object with the closed gripper first where none does), and
only that episode is replayed on camera and recorded. Each episode records the camera image,
the proprioception, the action and the object's pose.

    python 01_collect_demos.py --preset tiny                  # CI smoke run: 2 objects x 2 demos
    python 01_collect_demos.py --preset paper                 # 6 training objects x 60 demos
    python 01_collect_demos.py --objects "Mug D" Pan --demos 10
    python 01_collect_demos.py --ceiling --objects "Mug A" Pan  # expert success over 50 even yaws
    python 01_collect_demos.py --teleop keyboard --objects "Mug D" --demos 5   # a person's demos (README)
    python 01_collect_demos.py --preset tiny --export-hdf5     # + demos/<folder>.hdf5, robomimic's layout
    python 01_collect_demos.py --ceiling --objects all         # every object under DVK_ASSETS (resumable)
    python 01_collect_demos.py --preset paper --shard 2/6      # the 2nd of the 6 objects (a rerun resumes per episode)
    python 01_collect_demos.py --dagger runs/inter_state-mlp_s0/policy.pt --dagger-base demos --out demos_dagger

Writes demos/<folder>.npz:
    images        uint8   T x H x W x 3   camera frames, upright
    proprio       float32 T x 9           eef pos (3), eef quat (4), gripper qpos (2)
    actions       float32 T x 4           OSC_POSITION (dx, dy, dz, grip) in [-1, 1]
    object_pose   float32 T x 7           object position xyz + quaternion wxyz (privileged state)
    episode_starts int64  E + 1           frame offsets: episode e is [starts[e], starts[e+1])
    yaw, xy, grasp_point, grasp_level     per episode: placement and the expert's grasp
    grasp_kind    str     E               rim / handle / body (common.GRASP_KINDS)
    turn_deg      float   E               the turn the closed gripper gave the object first (0: none)
    steady_plan   bool    E               with --steady-plans: the episode is the plan swept for its yaw
    seed, image_size, camera, object, control_hz; steady_plans (the sweep's yaws, with --steady-plans)
    source        str     E               "scripted", "teleop" or "dagger" per episode (absent: all scripted)
    takeover_step int     E               with --dagger: the policy's steps before the expert took over (0: a demo)
and demos/<folder>_contact.png, a contact sheet of demo frames. Until an object is finished, its
episodes so far are in demos/<folder>.episodes/ (an interrupted run continues from them and writes
the same bytes as an uninterrupted one: same seed and preset, same file). --ceiling writes
results/expert_ceiling.json instead (results/tiny/ for --preset tiny): the benchmark's ceiling, printed
beside every result.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

import common as C


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(C.PRESETS), default="cpu", help="named size of the run")
    p.add_argument("--objects", nargs="+", help="paper names (\"Mug D\") or GSO folder names, or 'all' (every folder under DVK_ASSETS); default: the preset's")
    p.add_argument("--demos", type=int, help="successful demonstrations per object; default: the preset's")
    p.add_argument("--image-size", type=int, help="square camera resolution in pixels; default: the preset's")
    p.add_argument("--out", type=Path, default=Path("demos"), help="output folder for <object>.npz")
    p.add_argument("--seed", type=int, default=0, help="seed of yaws, placements and expert noise")
    p.add_argument("--camera", choices=sorted(C.CAMERAS), default=C.DEFAULT_CAMERA, help="the policy camera "
                   "(common.CAMERAS); recorded in the demos, and 03-05 render through the same one")
    p.add_argument("--force", action="store_true", help="recollect objects whose .npz already exists (with --ceiling: remeasure objects already in the JSON, "
                   "also where it holds more yaws)")
    p.add_argument("--dart", type=float, default=0.0, help="DART: std of Gaussian noise added to the executed "
                   "dx, dy, dz while the grip is not closing (action units; 0.1 = 5 mm per step); the recorded label stays the "
                   "expert's clean action")
    p.add_argument("--dart-turn", action="store_true", help="with --dart: the noise also while the closed gripper "
                   "turns the object first (it holds nothing then), so the demos show the push corrected")
    p.add_argument("--no-expert-noise", action="store_true", help="the expert's grasp point and approach "
                   "height without jitter (default: jittered by +-2 mm and a few cm of hover)")
    p.add_argument("--steady-plans", type=int, nargs="?", const=C.STEADY_YAWS, default=0, metavar="YAWS",
                   help="one plan per state: sweep the expert's plans over YAWS even yaws (default "
                   f"{C.STEADY_YAWS}) first and try, per episode, the swept choice that changes plan least from yaw to "
                   "yaw (without: the rehearsal's first plan that lifts, which jumps between plans)")
    p.add_argument("--dagger", type=Path, metavar="POLICY", help="DAgger: roll this trained policy.pt out at "
                   "demo-like placements (a seed stream apart from the demos'); where it fails, the expert takes over at a "
                   "step of its rollout and that part is recorded (common.dagger_takeover); written after --dagger-base's demos")
    p.add_argument("--dagger-base", type=Path, metavar="DIR", help="with --dagger: the demos the policy was trained on "
                   "(DIR/<folder>.npz); their first --dagger-base-demos episodes come first in the output (DAgger's aggregate)")
    p.add_argument("--dagger-base-demos", type=int, help="with --dagger: how many of the base's demos per object (default all)")
    p.add_argument("--dagger-rollouts", type=int, default=60, help="with --dagger: policy rollouts per object "
                   "(each failed one gives at most one episode)")
    p.add_argument("--ceiling", action="store_true", help="measure the expert over evenly spaced yaws instead")
    p.add_argument("--ceiling-yaws", type=int, default=50, help="yaws in the ceiling sweep (paper: 50 rollouts)")
    p.add_argument("--results", type=Path, help="where --ceiling writes its JSON; default results/ (tiny: results/tiny/)")
    # demonstration files (common.py "Demonstration files"): a person's demos, robomimic's HDF5 layout
    p.add_argument("--teleop", choices=["keyboard", "spacemouse"], help="a person drives the arm (robosuite.devices) "
                   "watching the camera; lifts are appended to <out>/<folder>.npz with source=teleop")
    p.add_argument("--teleop-sensitivity", type=float, default=1.0, help="--teleop: the device's position gain")
    C.add_shard_args(p, "objects (each object's seed is fixed by its place in the whole list)", "episodes")
    p.add_argument("--export-hdf5", nargs="?", const="", metavar="PATH", help="also write each npz as robomimic "
                   "HDF5 beside it (<out>/<folder>.hdf5, or PATH for one object); an existing npz is not recollected")
    args = p.parse_args()
    args.results = args.results or C.default_results(args.preset)
    return args


def collect_object(name: str, n_demos: int, image_size: int, max_attempts: int, seed: int, bar, dart: float = 0.0,
                   noise: bool = True, parts: Path | None = None, budget=None, camera: str = C.DEFAULT_CAMERA,
                   steady: int = 0, dart_turn: bool = False, dagger=None):
    """Run expert episodes on one object until n_demos succeed; return arrays for the .npz.
    Each attempt is rehearsed with the camera off (the expert tries its ranked pinches until one
    lifts); only the pinch that lifted is replayed with the camera on and recorded. MuJoCo is
    deterministic, so the replay must repeat the rehearsal's actions exactly (checked).
    Every finished episode is kept in `parts` with the rng's state after it, so an interrupted
    collection continues where it stopped and writes the same file as an uninterrupted one.
    With `steady` (--steady-plans) the expert first sweeps its plans over that many yaws and then tries,
    per episode, the plan that changes least from yaw to yaw (common.ScriptedExpert.steady_plans).
    With dagger = (a LivePolicy, its digest) (--dagger), each attempt is the policy's rollout, and where it fails the
    expert's takeover from a step of it (common.dagger_takeover) is the episode, the policy's steps
    replayed before it unrecorded. Returns (None, None) when `budget` (--stop-after) ends the run first."""
    policy = dagger[0] if dagger else None
    rng = np.random.default_rng(seed if policy is None else [seed, 1])      # DAgger: placements apart from the demos'

    env = C.make_env(name, image_size=image_size, render=True, seed=seed, camera=camera)
    expert = C.ScriptedExpert(env, rng, noise=noise, tries=3)
    ident = dict(seed=seed, image_size=image_size, dart=dart, noise=noise, camera=camera)
    if steady:                                                   # before DART: the sweep is noise-free
        ident["steady"] = steady
        _, changes_before, changes = expert.steady_plans(steady, bar_desc=f"{C.display_name(env.geometry.folder)} plan sweep")
        print(f"{C.display_name(env.geometry.folder)}: over {steady} yaws the rehearsal's first plan that lifts "
              f"changes {changes_before} times, the steady choice {changes} times", flush=True)
    env.action_noise, env.dart_turn = dart, dart_turn            # DART: the executed actions are perturbed
    if dart_turn:                                                # only then: the default ident stays as it was
        ident["dart_turn"] = True
    if policy is not None:
        ident["dagger"] = dagger[1]
    eps, state = C.load_episodes(parts, ident)                   # an interrupted run's episodes, in order
    attempts, t0, replay_s, policy_lifts = 0, time.time(), 0.0, 0
    if state:
        rng.bit_generator.state, attempts, replay_s = state["rng"], state["attempts"], state["replay_s"]
        policy_lifts = state.get("policy_lifts", 0)
        bar.update(len(eps) if policy is None else attempts)   # --dagger: the bar counts rollouts
    while len(eps) < n_demos and attempts < max_attempts:
        attempts += 1
        yaw = float(rng.uniform(0, 2 * np.pi))                   # uniform over 360 deg
        xy = rng.uniform(-0.01, 0.01, 2)                         # small placement jitter (m)
        env.noise_seed = seed * 7919 + attempts                  # DART noise of this attempt (and its replay)
        rehearsal, takeover = [], 0
        if policy is None:
            plan, _ = expert.plan(yaw, xy, rehearsal=rehearsal)  # camera off
        else:                                                    # DAgger: where the policy fails, the expert goes on
            actions, lifted = C.policy_rollout(env, policy, yaw, xy)
            policy_lifts += lifted
            plan, takeover = (None, 0) if lifted else C.dagger_takeover(expert, actions, yaw, xy, rng, rehearsal)
        if plan is None:
            bar.update(policy is not None)
            continue
        ep_img, ep_pro, ep_act, ep_pose = [], [], [], []

        def record(obs, action):
            ep_img.append(C.image_from_obs(obs))
            ep_pro.append(C.proprio_from_obs(obs))
            ep_act.append(action)
            ep_pose.append(np.concatenate(env.object_pose()).astype(np.float32))   # xyz + quat wxyz

        t_replay = time.time()
        lifted = expert.run(expert.replay(env.reset(), actions[:takeover] if takeover else ()), plan, live=record)
        replay_s += time.time() - t_replay
        if not lifted or not np.array_equal(np.stack(ep_act), np.stack(rehearsal)):
            raise C.DVKError(f"the camera replay of a rehearsed {name!r} episode (yaw {np.degrees(yaw):.1f} deg) "
                             "differs from its rehearsal; the simulation is not deterministic here")
        eps.append(dict(images=np.stack(ep_img).astype(np.uint8), proprio=np.stack(ep_pro), actions=np.stack(ep_act),
                        object_pose=np.stack(ep_pose), yaw=yaw, xy=xy, grasp_point=plan.grasp.point,
                        grasp_level=plan.grasp.level, grasp_kind=plan.grasp.kind, turn_deg=np.degrees(plan.turn),
                        steady_plan=plan.steady, takeover_step=takeover))
        C.save_episode(parts, len(eps) - 1, eps[-1], dict(ident=ident, rng=rng.bit_generator.state, attempts=attempts,
                                                         replay_s=replay_s, policy_lifts=policy_lifts))
        bar.update(1)
        bar.set_postfix(attempts=attempts, episodes=len(eps), frames=sum(len(e["actions"]) for e in eps))
        if budget is not None and budget.spend() and len(eps) < n_demos:
            env.close()
            return None, None
    seconds = time.time() - t0
    render_s, step_s = C.time_one_render(env, image_size), C.time_one_step(env)
    env.close()
    episodes = {k: [e[k] for e in eps] for k in C.EPISODE_FIELDS}
    kinds = {k: episodes["grasp_kind"].count(k) for k in C.GRASP_KINDS if k in episodes["grasp_kind"]}
    kinds["turned first"] = int(np.count_nonzero(episodes["turn_deg"]))
    steady_plan = np.array([bool(e.get("steady_plan", False)) for e in eps])
    if policy is not None:
        kinds["the policy lifted it itself"] = policy_lifts
    if steady:
        kinds["steady plan"] = int(steady_plan.sum())           # the rest: it failed there, the rehearsal's order lifted
    frames = sum(len(e["actions"]) for e in eps)
    stats = dict(attempts=attempts, successes=len(eps), frames=frames, seconds=seconds,
                 render_ms=1000 * render_s, step_ms=1000 * step_s, kinds=kinds,
                 replay_ms=1000 * replay_s / max(frames, 1))
    if policy is not None and not eps:                           # the policy lifted at every placement
        return {}, stats
    if stats["successes"] == 0:
        raise C.DVKError(f"the expert lifted {name!r} in none of {attempts} attempts; nothing was written")
    arrays = dict(
        **{k: np.concatenate([e[k] for e in eps]) for k in ("images", "proprio", "actions", "object_pose")},
        episode_starts=np.cumsum([0] + [len(e["actions"]) for e in eps]).astype(np.int64),
        yaw=np.asarray(episodes["yaw"]), xy=np.asarray(episodes["xy"]),
        grasp_point=np.asarray(episodes["grasp_point"]), grasp_level=np.asarray(episodes["grasp_level"]),
        grasp_kind=np.asarray(episodes["grasp_kind"], dtype=np.str_), turn_deg=np.asarray(episodes["turn_deg"]),
        source=np.full(len(eps), "scripted" if policy is None else "dagger"), seed=np.int64(seed), image_size=np.int64(image_size), object=np.str_(env.geometry.folder),
        control_hz=np.int64(C.CONTROL_HZ), dart=np.float64(dart), expert_noise=np.bool_(noise), camera=np.str_(json.dumps(C.camera_spec(camera))))
    if steady:                                                   # only then: the default layout stays as it was
        arrays.update(steady_plans=np.int64(steady), steady_plan=steady_plan)
    if dart_turn:
        arrays.update(dart_turn=np.bool_(True))
    if policy is not None:
        arrays.update(takeover_step=np.array([e["takeover_step"] for e in eps], np.int64))
    return arrays, stats


def contact_sheet(arrays: dict, path: Path, episodes: int = 4, per_episode: int = 6) -> None:
    """A grid of frames (rows: episodes, columns: evenly spaced steps) so a person sees the camera."""
    from PIL import Image

    starts = arrays["episode_starts"]
    rows = []
    for e in range(min(episodes, len(starts) - 1)):
        idx = np.linspace(starts[e], starts[e + 1] - 1, per_episode).astype(int)
        rows.append(np.concatenate([arrays["images"][i] for i in idx], axis=1))
    fd_img = Image.fromarray(np.concatenate(rows, axis=0))
    tmp = path.with_suffix(".tmp.png")
    fd_img.save(tmp)
    tmp.replace(path)


def measure_ceiling(names: list[str], n_yaws: int, out_dir: Path, seed: int, force: bool = False) -> None:
    """Expert success over n_yaws evenly spaced yaws per object (no noise, up to 6 rehearsed
    pinches per yaw): the best a policy trained on these demos can expect; 05_evaluate.py prints it
    beside every result. Resumable: objects already in the JSON over as many yaws or more are
    skipped unless force, so a smaller sweep (the tiny Quick start's 2 yaws) never replaces the
    benchmark's 50-yaw ceiling. An object without any pinch gets rate 0 and the reason."""
    path = out_dir / "expert_ceiling.json"
    table = json.loads(path.read_text()) if path.exists() else {}
    yaws = np.arange(n_yaws) * 360.0 / n_yaws
    for name in names:
        folder = C.resolve_object(name).name
        have = len(table.get(folder, {}).get("yaws_deg", []))
        if not force and have >= n_yaws:
            print(f"{C.display_name(folder):>12}: in {path} already over {have} yaws, skipping "
                  f"(pass --force to remeasure)")
            continue
        env = C.make_env(name, render=False, seed=seed)
        t0, kinds, turns, reason = time.time(), [], [], None
        try:
            expert = C.ScriptedExpert(env, np.random.default_rng(seed), noise=False, tries=6)
        except C.DVKError as e:
            expert, reason = None, str(e)
        for y in C.progress(yaws, desc=C.display_name(folder)):
            plan = expert.plan(np.radians(y))[0] if expert is not None else None
            kinds.append(plan.grasp.kind if plan is not None else None)
            turns.append(round(float(np.degrees(plan.turn)), 1) if plan is not None else None)
        env.close()
        success = [k is not None for k in kinds]
        entry = dict(name=C.display_name(folder), yaws_deg=yaws.tolist(), success=success,
                     rate=float(np.mean(success)), grasp_kind=kinds, turn_deg=turns,
                     failed_yaws_deg=[float(y) for y, s in zip(yaws, success) if not s],
                     grasp_rule=C.GRASP_RULE, seconds=round(time.time() - t0, 1))
        if reason is not None:
            entry["reason"] = reason
        with C.file_lock(path.with_name(f".{path.name}.lock")):          # another sweep (shard) may add objects
            table = json.loads(path.read_text()) if path.exists() else {}
            table[folder] = entry
            C.save_json_atomic(path, table)      # after each object: an interrupted sweep keeps the rest
        mix = {k: kinds.count(k) for k in C.GRASP_KINDS if k in kinds}
        print(f"{C.display_name(folder):>12}: expert lifts it at {np.mean(success):.0%} of {n_yaws} yaws "
              f"({time.time() - t0:.0f} s; pinches {mix}, turned first at {[y for y, t in zip(yaws, turns) if t]}); "
              f"fails at {entry['failed_yaws_deg']}"
              + (f"; {reason}" if reason else ""), flush=True)
    print(f"wrote {path}")


def main():
    args = parse_args()
    preset = C.PRESETS[args.preset]
    names = args.objects or preset["objects"]
    if names == ["all"]:                       # every folder under DVK_ASSETS, the training objects first
        train = [C.resolve_object(n).name for n in C.TRAINING_OBJECTS]
        names = train + [f for f in C.available_folders() if f not in train]
    names = [C.canonical_name(n) for n in names]
    folders = [C.resolve_object(n).name for n in names]         # unknown names fail here, before any work
    if args.ceiling:
        C.ensure_writable_dir(args.results)
        measure_ceiling([n for _, n in C.shard_of(names, args.shard)], args.ceiling_yaws, args.results, args.seed, args.force)
        return
    out = C.ensure_writable_dir(args.out)
    if args.teleop:                                              # a person's demos (common.record_teleop)
        C.record_teleop(args.teleop, args.objects or [], out, args.demos or 1, args.image_size or preset["image_size"],
                        args.seed, args.teleop_sensitivity, keep_size=args.image_size is None, camera=args.camera)
        if args.export_hdf5 is not None:
            C.export_hdf5(out, folders[:1], args.export_hdf5)
        return
    if args.dart_turn and not args.dart > 0:
        raise C.DVKError("--dart-turn widens DART's noise to the turn: give its std too, e.g. --dart 0.1 --dart-turn")
    if args.dagger and (args.dagger_base is None or args.dart):
        raise C.DVKError("--dagger rolls out its policy as trained (no --dart) and adds its takeovers to the demos "
                         "it was trained on: pass --dagger-base DIR")
    dagger = C.dagger_policy(args.dagger, folders) if args.dagger else None
    n_demos = args.dagger_rollouts if dagger else args.demos or preset["demos"]
    image_size = args.image_size or preset["image_size"]
    C.seed_everything(args.seed)
    summary, budget = [], C.WorkBudget(args.stop_after)
    for i, (name, folder) in C.shard_of(list(zip(names, folders)), args.shard):   # seed from i: any shard, same file
        path, parts = out / f"{folder}.npz", C.episodes_dir(out, folder)
        if path.exists() and not args.force:
            print(f"{path} exists, skipping {name!r} (pass --force to recollect)")
            continue
        if args.force and parts.exists():
            shutil.rmtree(parts)
        with C.progress(total=n_demos, desc=f"{C.display_name(folder)} {'rollouts' if dagger else 'demos'}") as bar:
            arrays, stats = collect_object(name, n_demos, image_size, n_demos if dagger else max(preset["max_attempts"], 4 * n_demos),
                                           args.seed + 1000 * i, bar, args.dart, not args.no_expert_noise, parts, budget,
                                           args.camera, args.steady_plans, args.dart_turn, dagger)
        if arrays is None:
            print(f"{C.display_name(folder)}: {C.STOPPED} (episodes so far in {parts})")
            break
        if dagger:                       # DAgger's aggregate D u D_pi: the base's demos first, then the takeovers
            arrays = C.dagger_aggregate(C.load_demos(args.dagger_base, name, args.preset), args.dagger_base_demos, arrays)
        C.save_npz_atomic(path, **arrays)
        shutil.rmtree(parts, ignore_errors=True)
        contact_sheet(arrays, out / f"{folder}_contact.png")
        summary.append((C.display_name(folder), stats))
        if budget.spent:
            print(C.STOPPED)
            break
    for name, s in summary:
        print(f"{name:>12}: {s['attempts']} attempts, {s['successes']} successes, {s['frames']} frames, "
              f"{s['seconds']:.0f} s ({1000 * s['seconds'] / max(s['frames'], 1):.0f} ms/frame; "
              f"{s['replay_ms']:.0f} ms/frame of it in the camera replay = render + step; alone one {image_size}px "
              f"render {s['render_ms']:.0f} ms + one step {s['step_ms']:.0f} ms); pinches "
              + ", ".join(f"{k} {n}" for k, n in s["kinds"].items()))
    if args.export_hdf5 is not None:                             # robomimic's layout, beside each npz
        C.export_hdf5(out, folders, args.export_hdf5)


if __name__ == "__main__":
    C.run_main(main)
