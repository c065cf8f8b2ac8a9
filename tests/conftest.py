"""Test setup: the project root on sys.path, DVK_ASSETS defaulting to ../shared/gso, quiet bars."""
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("DVK_PROGRESS", "0")
os.environ.setdefault("DVK_OFFLINE", "1")          # tests never try to download objects
if "DVK_ASSETS" not in os.environ and (ROOT.parent / "shared" / "gso").is_dir():
    os.environ["DVK_ASSETS"] = str(ROOT.parent / "shared" / "gso")
