"""Test setup: the project root on sys.path, DVK_ASSETS defaulting to ../shared/gso, quiet bars,
and what every test file shares: run_script (a stage as a user runs it), one_line_error (the user
error contract: exit 2, one line on stderr) and the session fixtures tiny_demos and chain."""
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


def run_script(script, *args, ok=True, env=None, timeout=900, cwd=ROOT):
    """Run a stage script as a user would (env: extra environment variables; cwd: the folder it runs in);
    with ok=True it must exit 0."""
    r = subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=timeout, env={**os.environ, **(env or {})})
    if ok:
        assert r.returncode == 0, f"{script} failed:\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    return r


def one_line_error(r, *words):
    """The user-error contract: exit status 2 and exactly one line on stderr, 'error: ...', holding
    each of `words`. Returns the line."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), \
        f"exit {r.returncode}, stderr:\n{r.stderr[-3000:]}"
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory):
    """Stage 01 at --preset tiny, run once per test session: (demos folder, CompletedProcess)."""
    out = tmp_path_factory.mktemp("demos")
    return out, run_script("01_collect_demos.py", "--preset", "tiny", "--out", out)


@pytest.fixture(scope="session")
def chain(tiny_demos, tmp_path_factory):
    """The README's tiny benchmark command, stage by stage, into a temporary folder, once per
    session: {demos, features, runs, results: folders; r02, r03, train, eval: CompletedProcess}."""
    demos, _ = tiny_demos
    t = tmp_path_factory.mktemp("chain")
    feats, runs, res = t / "features", t / "runs", t / "results"
    r02 = run_script("02_extract_features.py", "--preset", "tiny", "--demos", demos, "--out", feats)
    r03 = run_script("03_cluster_references.py", "--preset", "tiny", "--features", feats, "--demos", demos,
                     "--out", feats / "references.npz")
    run_script("01_collect_demos.py", "--ceiling", "--preset", "tiny", "--ceiling-yaws", 2, "--results", res)
    train = run_script("04_train_bc.py", "--preset", "tiny", "--demos", demos, "--features", feats,
                       "--references", feats / "references.npz", "--runs", runs)
    ev = run_script("05_evaluate.py", "--preset", "tiny", "--runs", runs, "--results", res,
                    "--references", feats / "references.npz")
    return dict(demos=demos, features=feats, runs=runs, results=res, r02=r02, r03=r03, train=train, eval=ev)


def user_error(script, *args, env=None):
    """Run a stage that must end in a user error; its one line (see one_line_error)."""
    return one_line_error(run_script(script, *args, ok=False, env=env))
