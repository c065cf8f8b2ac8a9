"""How far the object has moved when the expert closes on it, in demos that turned it first against
those that pinched it as it lay: the pinch after a turn starts from poses the start never shows
(stage 01's demos; per episode the object's xy at its last close against its xy at the first frame).

    python tests/turn_moves.py demos120s --objects Screwdriver

A diagnosis tool, not a test.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common as C  # noqa: E402


def moves_at_close(demo) -> tuple[np.ndarray, np.ndarray]:
    """(E,) metres the object's xy has moved from the episode's first frame to its last close (the
    gripper command's last rise to +1: after a turn, the pinch's close), and (E,) whether the
    episode turned the object first (turn_deg != 0)."""
    starts = np.asarray(demo["episode_starts"])
    if starts[-1] != len(demo["actions"]):                 # the bounds, with the end (as 01 writes them)
        starts = np.append(starts, len(demo["actions"]))
    moved = []
    for a, b in zip(starts[:-1], starts[1:]):
        grip = np.asarray(demo["actions"][a:b, 3])
        rises = np.flatnonzero((grip[1:] > 0.5) & (grip[:-1] <= 0.5)) + 1
        close = a + (rises[-1] if len(rises) else 0)
        moved.append(float(np.linalg.norm(demo["object_pose"][close, :2] - demo["object_pose"][a, :2])))
    return np.array(moved), np.asarray(demo["turn_deg"]) != 0


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("demos", type=Path, help="a stage-01 demos folder")
    p.add_argument("--objects", nargs="+", required=True, help="objects whose demos to read")
    args = p.parse_args()
    for name in args.objects:
        moved, turned = moves_at_close(C.load_demos(args.demos, name))
        for label, m in (("turned first", moved[turned]), ("pinched as it lay", moved[~turned])):
            if len(m):
                print(f"{name:>12s}, {label:17s} ({len(m):3d} demos): the object moved by the close "
                      f"median {100 * np.median(m):.1f} cm, 90% {100 * np.percentile(m, 90):.1f} cm, max {100 * m.max():.1f} cm")


if __name__ == "__main__":
    C.run_main(main)
