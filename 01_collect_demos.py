"""Stage 01 - expert demonstrations for the grasp-and-lift benchmark (paper Sec. V "Demonstrations").

The paper collects 60 spacemouse demonstrations per training object. Here a privileged scripted
expert (common.ScriptedExpert) grasps each object by its handle: the object's yaw is drawn
uniformly over 360 deg, the expert plans a handle grasp for that yaw from the object's geometry,
and only successful episodes are kept (so demos concentrate on the yaws a fixed-yaw gripper can
grasp, see the README's Stage 01). Each episode records the camera image, the proprioception and the action.

    python 01_collect_demos.py --preset tiny                  # CI smoke run: 2 objects x 2 demos
    python 01_collect_demos.py --preset paper                 # 6 training objects x 60 demos
    python 01_collect_demos.py --objects "Mug D" Pan --demos 10
    python 01_collect_demos.py --ceiling --objects "Mug A" Pan  # expert success over 50 even yaws
    python 01_collect_demos.py --teleop keyboard --objects "Mug D" --demos 5   # a person's demos (README)
    python 01_collect_demos.py --preset tiny --export-hdf5     # + demos/<folder>.hdf5, robomimic's layout

Writes demos/<folder>.npz:
    images        uint8   T x H x W x 3   camera frames, upright
    proprio       float32 T x 9           eef pos (3), eef quat (4), gripper qpos (2)
    actions       float32 T x 4           OSC_POSITION (dx, dy, dz, grip) in [-1, 1]
    object_pose   float32 T x 7           object world pos xyz + quat wxyz (privileged: state-mlp only)
    episode_starts int64  E + 1           frame offsets: episode e is [starts[e], starts[e+1])
    yaw, xy, grasp_point, grasp_level     per episode: placement and the expert's grasp
    seed, image_size, camera, object, control_hz
    source        str     E               "scripted" or "teleop" per episode (absent: all scripted)
and demos/<folder>_contact.png, a contact sheet of demo frames. --ceiling writes
results/expert_ceiling.json instead: the benchmark's ceiling, printed beside every result.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import common as C


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(C.PRESETS), default="cpu", help="named size of the run")
    p.add_argument("--objects", nargs="+", help="paper names (\"Mug D\") or GSO folder names; default: the preset's")
    p.add_argument("--demos", type=int, help="successful demonstrations per object; default: the preset's")
    p.add_argument("--image-size", type=int, help="square camera resolution in pixels; default: the preset's")
    p.add_argument("--out", type=Path, default=Path("demos"), help="output folder for <object>.npz")
    p.add_argument("--seed", type=int, default=0, help="seed of yaws, placements and expert noise")
    p.add_argument("--force", action="store_true", help="recollect objects whose .npz already exists")
    p.add_argument("--dart", type=float, default=0.0, help="DART: std of Gaussian noise added to the executed "
                   "dx, dy, dz while the grip is not closing (action units; 0.1 = 5 mm per step); the recorded label stays the "
                   "expert's clean action")
    p.add_argument("--no-expert-noise", action="store_true", help="the expert always takes its best grasp with "
                   "fixed waypoints (default: one of its best three at random, waypoints jittered by a few mm)")
    p.add_argument("--ceiling", action="store_true", help="measure the expert over evenly spaced yaws instead")
    p.add_argument("--ceiling-yaws", type=int, default=50, help="yaws in the ceiling sweep (paper: 50 rollouts)")
    p.add_argument("--results", type=Path, default=Path("results"), help="where --ceiling writes its JSON")
    # demonstration files (common.py "Demonstration files"): a person's demos, robomimic's HDF5 layout
    p.add_argument("--teleop", choices=["keyboard", "spacemouse"], help="a person drives the arm (robosuite.devices) "
                   "watching the camera; lifts are appended to <out>/<folder>.npz with source=teleop")
    p.add_argument("--teleop-sensitivity", type=float, default=1.0, help="--teleop: the device's position gain")
    p.add_argument("--export-hdf5", nargs="?", const="", metavar="PATH", help="also write each npz as robomimic "
                   "HDF5 beside it (<out>/<folder>.hdf5, or PATH for one object); an existing npz is not recollected")
    return p.parse_args()


def collect_object(name: str, n_demos: int, image_size: int, max_attempts: int, seed: int, bar, dart: float = 0.0,
                   noise: bool = True):
    """Run expert episodes on one object until n_demos succeed; return arrays for the .npz."""
    rng = np.random.default_rng(seed)
    env = C.make_env(name, image_size=image_size, render=True, seed=seed)
    expert = C.ScriptedExpert(env, rng, noise=noise, tries=3)
    env.action_noise = dart                                      # DART: the executed actions are perturbed
    images, proprio, actions, poses, starts = [], [], [], [], [0]
    episodes = {"yaw": [], "xy": [], "grasp_point": [], "grasp_level": []}
    attempts, render_s, t0 = 0, 0.0, time.time()
    while len(starts) - 1 < n_demos and attempts < max_attempts:
        attempts += 1
        yaw = float(rng.uniform(0, 2 * np.pi))                   # uniform over 360 deg
        xy = rng.uniform(-0.01, 0.01, 2)                         # small placement jitter (m)
        env.noise_seed = seed * 7919 + attempts                  # DART noise of this attempt (and its replay)
        ep_img, ep_pro, ep_act, ep_pose = [], [], [], []

        def record(obs, action):
            ep_img.append(C.image_from_obs(obs))
            ep_pro.append(C.proprio_from_obs(obs))
            ep_act.append(action)
            ep_pose.append(np.concatenate(env.object_pose()).astype(np.float32))   # xyz + quat wxyz

        plan, recorded = expert.plan(yaw, xy, live=record)        # first try live, then rehearsals
        if plan is None:
            continue
        if not recorded:                                         # a rehearsal lifted it: replay on camera
            for frames in (ep_img, ep_pro, ep_act, ep_pose):
                frames.clear()
            if not expert.run(env.reset(), plan, live=record):
                continue
        images += ep_img
        proprio += ep_pro
        actions += ep_act
        poses += ep_pose
        starts.append(len(images))
        for k, v in zip(episodes, (yaw, xy, plan.grasp.point, plan.grasp.level)):
            episodes[k].append(v)
        bar.update(1)
        bar.set_postfix(attempts=attempts, frames=len(images))
    render_s = time_one_render(env, image_size)
    env.close()
    stats = dict(attempts=attempts, successes=len(starts) - 1, frames=len(images), seconds=time.time() - t0,
                 render_ms=1000 * render_s)
    if stats["successes"] == 0:
        raise C.DVKError(f"the expert lifted {name!r} in none of {attempts} attempts; nothing was written")
    arrays = dict(
        images=np.stack(images).astype(np.uint8), proprio=np.stack(proprio), actions=np.stack(actions),
        object_pose=np.stack(poses), episode_starts=np.asarray(starts, dtype=np.int64),
        yaw=np.asarray(episodes["yaw"]), xy=np.asarray(episodes["xy"]),
        grasp_point=np.asarray(episodes["grasp_point"]), grasp_level=np.asarray(episodes["grasp_level"]),
        seed=np.int64(seed), image_size=np.int64(image_size), object=np.str_(env.geometry.folder),
        control_hz=np.int64(C.CONTROL_HZ), dart=np.float64(dart), expert_noise=np.bool_(noise), camera=np.str_(json.dumps(C.camera_spec())))
    return arrays, stats


def time_one_render(env, image_size: int, repeats: int = 10) -> float:
    """Seconds for one camera render at this resolution: the floor of a recorded frame's cost."""
    env.sim.render(camera_name=C.CAMERA_NAME, width=image_size, height=image_size)
    t = time.perf_counter()
    for _ in range(repeats):
        env.sim.render(camera_name=C.CAMERA_NAME, width=image_size, height=image_size)
    return (time.perf_counter() - t) / repeats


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


def measure_ceiling(names: list[str], n_yaws: int, out_dir: Path, seed: int) -> None:
    """Expert success over n_yaws evenly spaced yaws per object (no noise): the best a policy
    trained on these demos can expect; 05_evaluate.py prints it beside every result."""
    path = out_dir / "expert_ceiling.json"
    table = json.loads(path.read_text()) if path.exists() else {}
    for name in names:
        env = C.make_env(name, render=False, seed=seed)
        expert = C.ScriptedExpert(env, np.random.default_rng(seed), noise=False, tries=6)
        yaws = np.arange(n_yaws) * 360.0 / n_yaws
        t0 = time.time()
        success = [expert.plan(np.radians(y))[0] is not None for y in C.progress(yaws, desc=C.display_name(env.geometry.folder))]
        env.close()
        table[env.geometry.folder] = dict(name=C.display_name(env.geometry.folder), yaws_deg=yaws.tolist(),
                                          success=[bool(s) for s in success], rate=float(np.mean(success)),
                                          failed_yaws_deg=[float(y) for y, s in zip(yaws, success) if not s])
        print(f"{C.display_name(env.geometry.folder):>12}: expert lifts it at {np.mean(success):.0%} of {n_yaws} yaws "
              f"({time.time() - t0:.0f} s); fails at {table[env.geometry.folder]['failed_yaws_deg']}")
        C.save_json_atomic(path, table)          # after each object: an interrupted sweep keeps the rest
    print(f"wrote {path}")


def main():
    args = parse_args()
    preset = C.PRESETS[args.preset]
    names = [C.canonical_name(n) for n in args.objects or preset["objects"]]
    folders = [C.resolve_object(n).name for n in names]         # unknown names fail here, before any work
    if args.ceiling:
        C.ensure_writable_dir(args.results)
        measure_ceiling(names, args.ceiling_yaws, args.results, args.seed)
        return
    out = C.ensure_writable_dir(args.out)
    if args.teleop:                                              # a person's demos (common.record_teleop)
        C.record_teleop(args.teleop, args.objects or [], out, args.demos or 1, args.image_size or preset["image_size"],
                        args.seed, args.teleop_sensitivity, keep_size=args.image_size is None)
        if args.export_hdf5 is not None:
            C.export_hdf5(out, folders[:1], args.export_hdf5)
        return
    n_demos = args.demos or preset["demos"]
    image_size = args.image_size or preset["image_size"]
    C.seed_everything(args.seed)
    summary = []
    for i, (name, folder) in enumerate(zip(names, folders)):
        path = out / f"{folder}.npz"
        if path.exists() and not args.force:
            print(f"{path} exists, skipping {name!r} (pass --force to recollect)")
            continue
        with C.progress(total=n_demos, desc=f"{C.display_name(folder)} demos") as bar:
            arrays, stats = collect_object(name, n_demos, image_size, max(preset["max_attempts"], 4 * n_demos),
                                           args.seed + 1000 * i, bar, args.dart, not args.no_expert_noise)
        C.save_npz_atomic(path, **arrays)
        contact_sheet(arrays, out / f"{folder}_contact.png")
        summary.append((C.display_name(folder), stats))
    for name, s in summary:
        print(f"{name:>12}: {s['attempts']} attempts, {s['successes']} successes, {s['frames']} frames, "
              f"{s['seconds']:.0f} s ({1000 * s['seconds'] / max(s['frames'], 1):.0f} ms/frame; "
              f"one {image_size}px render {s['render_ms']:.0f} ms)")
    if args.export_hdf5 is not None:                             # robomimic's layout, beside each npz
        C.export_hdf5(out, folders, args.export_hdf5)


if __name__ == "__main__":
    C.run_main(main)
