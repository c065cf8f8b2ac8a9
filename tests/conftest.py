"""Test setup: the project root on sys.path, DVK_ASSETS defaulting to ../shared/gso, quiet bars."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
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
