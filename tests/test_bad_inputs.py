"""Every stage script, run as a user runs it, on a corpus of broken inputs: each case must end in
ONE line on stderr ('error: ...' naming what is wrong and what to run), exit status 2 (130 for
Ctrl-C), no traceback, and nothing new or half-written in the case's output folders.

The corpus (CASES: one subprocess each, run in parallel, one per core; most fail in ~2 s, before any
model or simulator loads):
truncated, empty and foreign .npz files, npz files of the wrong stage, wrong shapes, NaN, wrong
dtypes, object names with spaces, letter case and non-ASCII letters, missing and unwritable
folders, a policy.pt of another backbone, broken JSON outputs and interrupted runs. Valid inputs
come from the session's tiny `chain` (conftest.py), edited one field at a time.
"""
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

import common as C
from conftest import ROOT, one_line_error, run_script

MUG = C.folder_name("Mug D")


def npz(path: Path, **arrays) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def edited(src: Path, dst: Path, **changes) -> Path:
    """A copy of the .npz src with some arrays replaced (a callable gets the old array)."""
    d = dict(np.load(src))
    for k, v in changes.items():
        d[k] = v(d[k]) if callable(v) else v
    return npz(dst, **d)


def cut(src: Path, dst: Path, nbytes: int) -> Path:
    """The first nbytes of src: what a full disk or a killed copy leaves."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes()[:nbytes])
    return dst


def blocked(t: Path) -> Path:
    """A folder path that cannot be created (a file is in the way): unwritable even for root."""
    (t / "a_file").write_text("not a folder")
    return t / "a_file" / "out"


def with_nan(a):
    a = a.astype(np.float32).copy()
    a.flat[7] = np.nan
    return a


def copied(src: Path, dst: Path) -> Path:
    return cut(src, dst, src.stat().st_size)


def bare_npy(dst: Path) -> Path:
    """An .npy array saved under a .npz name (np.save instead of np.savez)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "wb") as f:
        np.save(f, np.zeros(3))
    return dst


def written(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def policy_with(t: Path, ch: dict, **changes) -> Path:
    """A runs/ folder holding the chain's policy.pt with some meta fields changed."""
    blob = torch.load(ch["runs"] / "inter_dvk-mlp_s0" / "policy.pt", weights_only=True)
    blob.update(changes)
    (t / "runs" / "inter_dvk-mlp_s0").mkdir(parents=True)
    torch.save(blob, t / "runs" / "inter_dvk-mlp_s0" / "policy.pt")
    return t / "runs"


# One command line per stage, with the chain's valid inputs unless a case replaces one.

def s01(t, ch, *args, env=None):
    return "01_collect_demos.py", [*args], env


def s02(t, ch, demos=None, objects=("Mug D",), out=None):
    return "02_extract_features.py", ["--preset", "tiny", "--objects", *objects, "--demos", demos or ch["demos"],
                                      "--out", out or t / "features"], None


def s03(t, ch, features=None, out=None):
    return "03_cluster_references.py", ["--preset", "tiny", "--objects", "Mug D", "--demos", ch["demos"],
                                        "--features", features or ch["features"],
                                        "--out", out or t / "refs" / "references.npz"], None


def s04(t, ch, demos=None, refs=None, runs=None):
    return "04_train_bc.py", ["--preset", "tiny", "--objects", "Mug D", "--demos", demos or ch["demos"],
                              "--features", ch["features"], "--references", refs or ch["features"] / "references.npz",
                              "--runs", runs or t / "runs", "--eval-rollouts", 0], None


def s05(t, ch, *extra, runs=None, objects=("Mug A",), results=None):
    return "05_evaluate.py", ["--preset", "tiny", "--objects", *objects, "--no-train", "--runs", runs or ch["runs"],
                              "--results", results or t / "results", *extra], None


DEMO = lambda ch: ch["demos"] / f"{MUG}.npz"                       # noqa: E731  the chain's valid files
FEAT = lambda ch: ch["features"] / f"{MUG}.npz"                    # noqa: E731
REFS = lambda ch: ch["features"] / "references.npz"                # noqa: E731
POLICY = lambda ch: ch["runs"] / "inter_dvk-mlp_s0" / "policy.pt"  # noqa: E731
ONLINE = {"DVK_OFFLINE": "0"}          # downloads allowed: a bad name must not reach the network either

# name -> (build(tmp, chain) -> (script, args, env), words the one line must hold)
CASES = {
    # stage 01: object names, assets, output folders
    "01 name with a space": (lambda t, ch: s01(t, ch, "--objects", "Mug Z", "--out", t / "d", env=ONLINE),
                             ["'Mug Z' not found", "did you mean 'Mug D'"]),
    "01 unknown name in lower case": (lambda t, ch: s01(t, ch, "--objects", "mug zz", "--out", t / "d", env=ONLINE),
                                      ["'mug zz' not found", "did you mean"]),
    "01 non-ASCII name": (lambda t, ch: s01(t, ch, "--objects", "Müg D", "--out", t / "d", env=ONLINE),
                          ["'Müg D' not found", "did you mean 'Mug D'"]),
    "01 name with a path in it": (lambda t, ch: s01(t, ch, "--objects", "../Mug D", "--out", t / "d", env=ONLINE),
                                  ["not found", "did you mean 'Mug D'"]),
    "01 object without assets": (lambda t, ch: s01(t, ch, "--objects", "Kidcup", "--out", t / "d"),
                                 ["'Kidcup' has no assets"]),
    "01 DVK_ASSETS missing": (lambda t, ch: s01(t, ch, "--preset", "tiny", "--out", t / "d",
                                                env={"DVK_ASSETS": str(t / "no_gso")}), ["is not a directory"]),
    "01 --out unwritable": (lambda t, ch: s01(t, ch, "--preset", "tiny", "--out", blocked(t)), ["not writable"]),
    "01 --ceiling --results unwritable": (lambda t, ch: s01(t, ch, "--ceiling", "--objects", "Mug D",
                                                            "--results", blocked(t)), ["not writable"]),
    # stage 02: the demos
    "02 demos folder missing": (lambda t, ch: s02(t, ch, demos=t / "no_demos"),
                                ["not found", 'python 01_collect_demos.py --preset tiny --objects "Mug D"']),
    "02 demo cut to 1000 bytes": (lambda t, ch: s02(t, ch, cut(DEMO(ch), t / "d" / f"{MUG}.npz", 1000).parent),
                                  ["unreadable (truncated", "01_collect_demos.py --preset tiny"]),
    "02 demo cut in half": (lambda t, ch: s02(t, ch, cut(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                         DEMO(ch).stat().st_size // 2).parent),
                            ["unreadable (truncated"]),
    "02 demo empty (0 bytes)": (lambda t, ch: s02(t, ch, cut(DEMO(ch), t / "d" / f"{MUG}.npz", 0).parent),
                                ["unreadable (empty)"]),
    "02 demo is a bare .npy": (lambda t, ch: s02(t, ch, bare_npy(t / "d" / f"{MUG}.npz").parent), ["unreadable"]),
    "02 stage-02 file given as a demo": (lambda t, ch: s02(t, ch, copied(FEAT(ch), t / "d" / f"{MUG}.npz").parent),
                                         ["lacks 'images'", "01_collect_demos.py"]),
    "02 grey images (no channel axis)": (lambda t, ch: s02(t, ch, edited(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                                         images=lambda a: a[..., 0]).parent),
                                         ["'images' should be uint8 T x H x W x 3"]),
    "02 float images (wrong dtype)": (lambda t, ch: s02(t, ch, edited(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                                      images=lambda a: a.astype(np.float32)).parent),
                                      ["'images' should be uint8", "float32"]),
    "02 proprio of the wrong width": (lambda t, ch: s02(t, ch, edited(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                                      proprio=lambda a: a[:, :7]).parent),
                                      ["'proprio'", "x 9"]),
    "02 NaN in the actions": (lambda t, ch: s02(t, ch, edited(DEMO(ch), t / "d" / f"{MUG}.npz", actions=with_nan).parent),
                              ["NaN"]),
    "02 episode_starts past the frames": (lambda t, ch: s02(t, ch, edited(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                                          episode_starts=lambda a: a + 5).parent),
                                          ["'episode_starts'"]),
    "02 unknown object name": (lambda t, ch: s02(t, ch, objects=["Mug Zz"]), ["'Mug Zz' not found", "did you mean"]),
    "02 --out unwritable": (lambda t, ch: s02(t, ch, out=blocked(t)), ["not writable"]),
    # stage 03: the features
    "03 features cut to 1000 bytes": (lambda t, ch: s03(t, ch, cut(FEAT(ch), t / "f" / f"{MUG}.npz", 1000).parent),
                                      ["unreadable", "02_extract_features.py --preset tiny"]),
    "03 demo file given as features": (lambda t, ch: s03(t, ch, copied(DEMO(ch), t / "f" / f"{MUG}.npz").parent),
                                       ["lacks 'keys'", "02_extract_features.py"]),
    "03 keys of the wrong grid": (lambda t, ch: s03(t, ch, edited(FEAT(ch), t / "f" / f"{MUG}.npz",
                                                                  keys=lambda a: a[:, :4]).parent),
                                  ["are not T x 8 x 8 x D"]),
    "03 integer keys (wrong dtype)": (lambda t, ch: s03(t, ch, edited(FEAT(ch), t / "f" / f"{MUG}.npz",
                                                                      keys=lambda a: a.astype(np.int16)).parent),
                                      ["should be floats"]),
    "03 NaN saliency": (lambda t, ch: s03(t, ch, edited(FEAT(ch), t / "f" / f"{MUG}.npz", saliency=with_nan).parent),
                        ["NaN"]),
    "03 features of another demo": (lambda t, ch: s03(t, ch, edited(FEAT(ch), t / "f" / f"{MUG}.npz",
                                                                    keys=lambda a: a[:-1], saliency=lambda a: a[:-1],
                                                                    frames=lambda a: a - 1).parent),
                                    ["frames but", "--force"]),
    "03 --out unwritable": (lambda t, ch: s03(t, ch, out=blocked(t) / "references.npz"), ["not writable"]),
    # stage 04: references, demos, the runs folder
    "04 references missing": (lambda t, ch: s04(t, ch, refs=t / "none.npz"),
                              ["not found", "03_cluster_references.py --preset tiny"]),
    "04 references empty (0 bytes)": (lambda t, ch: s04(t, ch, refs=cut(REFS(ch), t / "r.npz", 0)),
                                      ["unreadable (empty)"]),
    "04 stage-02 file given as references": (lambda t, ch: s04(t, ch, refs=copied(FEAT(ch), t / "r.npz")),
                                             ["lacks 'reference_features'"]),
    "04 references of the wrong width": (lambda t, ch: s04(t, ch, refs=edited(REFS(ch), t / "r.npz",
                                                                              reference_features=lambda a: a[:, :100])),
                                         ["m x 384"]),
    "04 NaN references": (lambda t, ch: s04(t, ch, refs=edited(REFS(ch), t / "r.npz", reference_features=with_nan)),
                          ["finite"]),
    "04 NaN in the demo's proprio": (lambda t, ch: s04(t, ch, demos=edited(DEMO(ch), t / "d" / f"{MUG}.npz",
                                                                           proprio=with_nan).parent),
                                     ["NaN", "01_collect_demos.py --preset tiny"]),
    "04 --runs unwritable": (lambda t, ch: s04(t, ch, runs=blocked(t)), ["not writable"]),
    # stage 05: policies, JSON outputs, names, folders
    "05 no policy yet": (lambda t, ch: s05(t, ch, runs=t / "no_runs"),
                         ["policy.pt not found", "04_train_bc.py --preset tiny"]),
    "05 policy.pt cut to 1000 bytes": (lambda t, ch: s05(t, ch, runs=cut(POLICY(ch), t / "runs" / "inter_dvk-mlp_s0" /
                                                                         "policy.pt", 1000).parents[1]),
                                       ["is not a policy written by 04_train_bc.py"]),
    "05 policy.pt of another backbone": (lambda t, ch: s05(t, ch, "--references", REFS(ch),
                                                           runs=policy_with(t, ch, backbone="dino_vits8")),
                                         ["another backbone / reference set", "retrain"]),
    "05 M/m ablation not trained": (lambda t, ch: s05(t, ch, "--methods", "dvk-mlp-M25m12"),
                                    ["--M 25 --m 12", "--references features/references_M25m12.npz"]),
    "05 unknown method": (lambda t, ch: s05(t, ch, "--methods", "dvk-transformer"), ["--methods 'dvk-transformer'"]),
    "05 non-ASCII test object": (lambda t, ch: s05(t, ch, objects=["Müg A"]), ["'Müg A' not found", "'Mug A'"]),
    "05 broken results JSON": (lambda t, ch: (written(t / "results" / "inter_dvk-mlp.json", '{"rollouts": 2,'),
                                              s05(t, ch))[1], ["inter_dvk-mlp.json is unreadable"]),
    "05 empty expert_ceiling.json": (lambda t, ch: (written(t / "results" / "expert_ceiling.json", ""),
                                                    s05(t, ch))[1], ["expert_ceiling.json is unreadable", "--ceiling"]),
    "05 --results unwritable": (lambda t, ch: s05(t, ch, results=blocked(t)), ["not writable"]),
}


def snapshot(t: Path) -> dict:
    """Every file and folder under t with its modification time (a new empty folder counts too)."""
    return {p: p.stat().st_mtime_ns for p in t.rglob("*")}


@pytest.fixture(scope="module")
def outcomes(chain, tmp_path_factory) -> dict:
    """{case: (CompletedProcess, files before, files after)}. The inputs are built one by one, the
    subprocesses run one per core at a time (each mostly waits on its imports), then each case's
    folder is listed again."""
    runs = {}
    for name, (build, _) in CASES.items():
        t = tmp_path_factory.mktemp("case")
        script, args, env = build(t, chain)
        runs[name] = (t, script, args, env, snapshot(t))

    def run(name):
        _, script, args, env, _ = runs[name]
        return run_script(script, *args, ok=False, env=env, timeout=300)

    with ThreadPoolExecutor(max(2, os.cpu_count() or 1)) as pool:
        done = dict(zip(runs, pool.map(run, runs)))
    return {name: (done[name], before, snapshot(t)) for name, (t, _, _, _, before) in runs.items()}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line(case, outcomes):
    r, before, after = outcomes[case]
    one_line_error(r, *CASES[case][1])
    assert after == before, "the failed run wrote or changed files"          # nothing half-written


def test_leftover_temp_file_of_an_interrupted_write_is_not_an_output(chain, tmp_path):
    """A killed writer leaves at most .<name>.<random>.npz.tmp beside the target (write_atomic):
    the next stage must not take it for the output."""
    copied(DEMO(chain), tmp_path / "d" / f".{MUG}.abc123.npz.tmp")
    script, args, _ = s02(tmp_path, chain, demos=tmp_path / "d")
    one_line_error(run_script(script, *args, ok=False), f"{MUG}.npz not found")


def test_ctrl_c_leaves_nothing_half_written(tmp_path):
    """Ctrl-C while stage 01 collects (its progress bar has started): one line, exit 130, no
    temporary file left, and any .npz present is whole."""
    out, log = tmp_path / "demos", tmp_path / "stderr.txt"
    with open(log, "w") as err:
        p = subprocess.Popen([sys.executable, str(ROOT / "01_collect_demos.py"), "--preset", "tiny", "--out", str(out)],
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, text=True,
                             env={**os.environ, "DVK_PROGRESS": "1"},
                             # a shell's background job ignores SIGINT and its children inherit that (Python
                             # then installs no KeyboardInterrupt): restore the terminal's default for the stage
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        t0 = time.time()
        while "demos:" not in log.read_text() and p.poll() is None and time.time() - t0 < 120:
            time.sleep(0.2)                          # wait for the first object's bar: collection has begun
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=120)
    lines = [l.strip() for l in log.read_text().replace("\r", "\n").splitlines() if l.strip()]
    assert p.returncode == 130 and lines[-1] == "interrupted: nothing half-written was left behind", lines[-5:]
    assert not any("Traceback" in l for l in lines)
    assert not [f for f in out.rglob("*") if ".tmp" in f.name]
    for f in out.glob("*.npz"):
        C.load_demo(f, "01")                         # a finished object is whole
