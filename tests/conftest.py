"""Test setup: the project root on sys.path, DVK_ASSETS defaulting to ../shared/gso, quiet bars."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")     # the machine may be shared: one thread per process (a busy
                                                  # core stalls every parallel op: a 7 s test took 115 s)
os.environ.setdefault("DVK_PROGRESS", "0")
os.environ.setdefault("DVK_OFFLINE", "1")          # tests never try to download objects
if "DVK_ASSETS" not in os.environ and (ROOT.parent / "shared" / "gso").is_dir():
    os.environ["DVK_ASSETS"] = str(ROOT.parent / "shared" / "gso")


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory):
    """Stage 01 at --preset tiny, run once per test session: (demos folder, CompletedProcess)."""
    out = tmp_path_factory.mktemp("demos")
    result = subprocess.run([sys.executable, str(ROOT / "01_collect_demos.py"), "--preset", "tiny", "--out", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    return out, result


def run_script(script, *args, ok=True):
    """Run a stage script as a user would; with ok=True it must exit 0."""
    r = subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    if ok:
        assert r.returncode == 0, f"{script} failed:\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="session")
def chain(tiny_demos, tmp_path_factory):
    """The README's tiny benchmark command, stage by stage, into a temporary folder."""
    demos, _ = tiny_demos
    t = tmp_path_factory.mktemp("chain")
    feats, runs, res = t / "features", t / "runs", t / "results"
    run_script("02_extract_features.py", "--preset", "tiny", "--demos", demos, "--out", feats)
    run_script("03_cluster_references.py", "--preset", "tiny", "--features", feats, "--demos", demos,
               "--out", feats / "references.npz")
    run_script("01_collect_demos.py", "--ceiling", "--preset", "tiny", "--ceiling-yaws", 2, "--results", res)
    train = run_script("04_train_bc.py", "--preset", "tiny", "--demos", demos, "--features", feats,
                       "--references", feats / "references.npz", "--runs", runs)
    ev = run_script("05_evaluate.py", "--preset", "tiny", "--runs", runs, "--results", res,
                    "--references", feats / "references.npz")
    return dict(demos=demos, features=feats, runs=runs, results=res, train=train, eval=ev)
