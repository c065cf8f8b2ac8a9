"""Shared mechanics of the DVK pipeline (paper: "Generalizable Imitation Learning Through
Pre-Trained Representations"). Each numbered stage script imports from here:

  objects      the 24 benchmark objects (Sec. V), the intra/inter splits, the asset resolver and
               the GSO-folder -> robosuite object builder
  environment  Panda + OSC_POSITION grasp-and-lift task with one fixed RGB camera (Sec. V "Task")
  expert       a privileged scripted grasp expert that stands in for the paper's spacemouse demos
  io           presets, atomic .npz writes, one-line user errors, seeding

Read top to bottom; every function is used by at least one stage script or test.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import logging
import math
import os
import random
import shutil
import sys
import tempfile
import urllib.request
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco loads
import numpy as np

# ---------------------------------------------------------------------------------------------
# Errors and small I/O helpers
# ---------------------------------------------------------------------------------------------


class DVKError(Exception):
    """An error the user can cause (missing file, wrong stage order, bad name). The stage scripts
    print its message as one line and exit non-zero, without a traceback."""


def run_main(main):
    """Call a stage's main(); a DVKError becomes one line on stderr and exit status 2."""
    try:
        main()
    except DVKError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted: nothing half-written was left behind", file=sys.stderr)
        sys.exit(130)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:
        pass


def ensure_writable_dir(path: Path) -> Path:
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=path, prefix=".probe", delete=True)
        probe.close()
    except OSError as e:
        raise DVKError(f"output directory {path} is not writable ({e.strerror}); pass another --out")
    return path


def save_npz_atomic(path: Path, **arrays) -> None:
    """Write an .npz next to its final name, then rename: a later stage never sees a half file."""
    path = Path(path)
    ensure_writable_dir(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_json_atomic(path: Path, obj) -> None:
    path = Path(path)
    ensure_writable_dir(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_npz(path: Path, what_to_run: str) -> dict:
    """Load a stage output; a missing file names the command that makes it."""
    path = Path(path)
    if not path.exists():
        raise DVKError(f"{path} not found; run `{what_to_run}` first")
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def progress(iterable=None, **kwargs):
    """tqdm progress bar on stderr (disabled with DVK_PROGRESS=0, e.g. in logs)."""
    from tqdm import tqdm

    return tqdm(iterable, disable=os.environ.get("DVK_PROGRESS") == "0", dynamic_ncols=True, **kwargs)


# Named presets: the only configuration beyond argparse. Each stage reads its own entries.
#   tiny  - CI smoke run: 2 training objects, 2 demos each, small images (minutes)
#   cpu   - what a 2-core laptop runs in hours
#   paper - the paper's protocol (Sec. V-VI): 60 demos per object, 50 rollouts x 3 seeds
PRESETS = {
    "tiny": dict(objects=["Mug D", "Screwdriver"], demos=2, image_size=96, max_attempts=12),
    "cpu": dict(objects=["Mug D", "Pan", "Screwdriver"], demos=20, image_size=224, max_attempts=120),
    "paper": dict(objects=["Mug A", "Mug B", "Mug C", "Mug D", "Pan", "Screwdriver"], demos=60,
                  image_size=224, max_attempts=400),
}


# ---------------------------------------------------------------------------------------------
# Objects (paper Sec. V, Fig. 4): 24 GSO objects, intra-class folds, inter-class split
# ---------------------------------------------------------------------------------------------

# paper name -> GSO folder (../shared/gso/SOURCES.md). None = no GSO object identified.
PAPER_OBJECTS: dict[str, str | None] = {
    "Mug A": "ACE_Coffee_Mug_Kristen_16_oz_cup",
    "Mug B": "Cole_Hardware_Mug_Classic_Blue",
    "Mug C": "Threshold_Porcelain_Coffee_Mug_All_Over_Bead_White",
    "Mug D": "Room_Essentials_Mug_White_Yellow",
    "Pan": "Chefmate_8_Frypan",
    "Screwdriver": "Craftsman_Grip_Screwdriver_Phillips_Cushion",
    "Teapot": "Threshold_Porcelain_Teapot_White",
    "Pitcher": "Threshold_Porcelain_Pitcher_White",
    "Coffee": "Black_Decker_CM2035B_12Cup_Thermal_Coffeemaker",
    "Kidcup": None,
    "Hammer": "Cole_Hardware_Hammer_Black",
    "Spatula": "OXO_Cookie_Spatula",
    "Magnifying Glass": "Magnifying_Glassassrt",
    "Hair Straightener": "Remington_1_12_inch_Hair_Straightener",
    "Spoonrest": "Threshold_Porcelain_Spoon_Rest_White",
    "DustPan": "Ocedar_Snap_On_Dust_Pan_And_Brush_1_ct",
    "Basket": "Spritz_Easter_Basket_Plastic_Teal",
    "Bell": "Cole_Hardware_School_Bell_Solid_Brass_38",
    "C-Clamp": "Pony_C_Clamp_1440",
    "Honeydip": "Cole_Hardware_Mini_Honey_Dipper",
    "Shoe1": "Reebok_TURBO_RC",
    "Shoe2": "Reebok_CL_RAYEN",
    "Rattle": "BIRD_RATTLE",
    "Lion Toy": "My_First_Rolling_Lion",
}
MUGS = ["Mug A", "Mug B", "Mug C", "Mug D"]
# Intra-class (Sec. V): leave-one-out over the 4 mugs -> 4 folds of 3 train / 1 test.
INTRA_FOLDS = [{"train": [m for m in MUGS if m != test], "test": [test]} for test in MUGS]
# Inter-class (Sec. V): train on the yellow mug, the pan and the screwdriver; test on the rest.
INTER_TRAIN = ["Mug D", "Pan", "Screwdriver"]
INTER_TEST = [name for name in PAPER_OBJECTS if name not in INTER_TRAIN]  # 21 unseen objects
TRAINING_OBJECTS = MUGS + ["Pan", "Screwdriver"]  # the 6 objects the expert must grasp

# Canonical public source of the MuJoCo-ready GSO conversion (kevinzakka/mujoco_scanned_objects).
GSO_REPO_ZIP = "https://github.com/kevinzakka/mujoco_scanned_objects/archive/refs/heads/main.zip"
GSO_RAW = "https://raw.githubusercontent.com/kevinzakka/mujoco_scanned_objects/main/models/{name}/{file}"
CACHE_DIR = Path(os.environ.get("DVK_CACHE", Path.home() / ".cache" / "dvk"))


def folder_name(name: str) -> str:
    """Paper name ("Mug D") or GSO folder name -> GSO folder name."""
    if name in PAPER_OBJECTS:
        folder = PAPER_OBJECTS[name]
        if folder is None:
            raise DVKError(f"object {name!r} has no identified GSO folder (see ../shared/gso/SOURCES.md)")
        return folder
    return name


def display_name(folder: str) -> str:
    for paper, f in PAPER_OBJECTS.items():
        if f == folder:
            return paper
    return folder


def _is_object_folder(path: Path) -> bool:
    return (path / "model.obj").is_file() and any(path.glob("model_collision_*.obj"))


def assets_root() -> Path | None:
    root = os.environ.get("DVK_ASSETS")
    if root is None:
        return None
    root = Path(root)
    if not root.is_dir():
        raise DVKError(f"DVK_ASSETS={root} is not a directory; point it at a GSO folder tree, e.g. "
                       "export DVK_ASSETS=../shared/gso")
    return root


def available_folders() -> list[str]:
    found = set()
    for root in [assets_root(), CACHE_DIR / "gso"]:
        if root is not None and root.is_dir():
            found |= {p.name for p in root.iterdir() if _is_object_folder(p)}
    return sorted(found)


def download_object(folder: str, dest_root: Path) -> Path:
    """Fetch one object of kevinzakka/mujoco_scanned_objects (model.obj, texture.png,
    model_collision_*.obj) into dest_root/folder. Needs network access (not available in CI)."""
    dest = dest_root / folder
    tmp = Path(tempfile.mkdtemp(dir=ensure_writable_dir(dest_root), prefix=f".{folder}."))
    try:
        def fetch(file: str) -> bool:
            try:
                with urllib.request.urlopen(GSO_RAW.format(name=folder, file=file), timeout=30) as r:
                    (tmp / file).write_bytes(r.read())
                return True
            except urllib.error.HTTPError as e:
                if e.code == 404:
                    return False
                raise
        if not fetch("model.obj"):
            raise DVKError(f"{folder!r} is not an object of kevinzakka/mujoco_scanned_objects")
        fetch("texture.png")
        fetch("material.mtl")
        i = 0
        while fetch(f"model_collision_{i}.obj"):
            i += 1
        if i == 0:
            raise DVKError(f"{folder!r}: no collision pieces at the source")
        os.replace(tmp, dest)
    except (urllib.error.URLError, OSError) as e:
        raise DVKError(f"could not download {folder!r} ({e}); set DVK_ASSETS to a local GSO tree")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def resolve_object(name: str, download: bool = True) -> Path:
    """Find an object's folder: $DVK_ASSETS/<folder>, then $DVK_CACHE/gso/<folder>, then download
    it from the canonical source. An unknown name ends in one line with close matches."""
    folder = folder_name(name)
    root = assets_root()
    for base in [root, CACHE_DIR / "gso"]:
        if base is not None and _is_object_folder(base / folder):
            return base / folder
    known = sorted(set(PAPER_OBJECTS) | set(available_folders()))
    close = [] if name in known else difflib.get_close_matches(name, known, n=3, cutoff=0.5)
    hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
    if download and os.environ.get("DVK_OFFLINE") != "1":
        try:
            return download_object(folder, CACHE_DIR / "gso")
        except DVKError as e:
            raise DVKError(f"object {name!r} not found under DVK_ASSETS={root}{hint}; {e}") from None
    raise DVKError(f"object {name!r} not found under DVK_ASSETS={root}{hint}; "
                   "set DVK_ASSETS to a folder of GSO objects (e.g. export DVK_ASSETS=../shared/gso)")


# --- mesh geometry (plain numpy: the builder needs bounding boxes, volumes and hull planes) ---


def read_obj_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices V x 3 and triangle faces F x 3 (0-based) of a Wavefront .obj (polygons fanned)."""
    verts, faces = [], []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def mesh_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Volume of a closed triangle mesh (divergence theorem); hull orientation may be flipped."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


@dataclass
class ObjectGeometry:
    folder: str
    path: Path
    centre: np.ndarray          # 3, bounding-box centre of the visual mesh in the file's frame
    extents: np.ndarray         # 3, bounding-box sides (m)
    hulls: list[np.ndarray]     # convex collision pieces, vertices recentred (each V x 3)
    volumes: np.ndarray         # per-piece volume (m^3)
    texture: Path | None


def load_geometry(name: str) -> ObjectGeometry:
    path = resolve_object(name)
    verts, _ = read_obj_mesh(path / "model.obj")
    if len(verts) == 0:
        raise DVKError(f"{path / 'model.obj'} has no vertices; the object folder is damaged")
    lo, hi = verts.min(0), verts.max(0)
    centre = (lo + hi) / 2
    pieces = sorted(path.glob("model_collision_*.obj"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    hulls, volumes = [], []
    for p in pieces:
        v, f = read_obj_mesh(p)
        if len(v) < 4:
            continue
        hulls.append(v - centre)
        volumes.append(max(mesh_volume(v, f), 1e-9))
    tex = path / "texture.png"
    return ObjectGeometry(path.name, path, centre, hi - lo, hulls, np.asarray(volumes), tex if tex.exists() else None)


OBJECT_MASS = 0.3                         # kg, spread over the pieces by volume (DESIGN.md)
OBJECT_FRICTION = "1.5 0.01 0.0001"       # sliding, torsional, rolling; with condim 4
UNTEXTURED_RGBA = "0.55 0.55 0.6 1"


def object_mjcf(geom: ObjectGeometry) -> str:
    """MJCF of a GSO folder as a robosuite object: visual mesh (group 1, textured when a texture
    exists), convex collision pieces (group 0) with explicit masses, recentred on the bounding box,
    plus the bottom/top/horizontal-radius sites robosuite's placement code reads."""
    c = geom.centre
    masses = OBJECT_MASS * geom.volumes / geom.volumes.sum()
    offset = " ".join(f"{-x:.6f}" for x in c)
    assets = [f'<mesh name="visual" file="{geom.path / "model.obj"}" refpos="0 0 0"/>']
    if geom.texture is not None:
        assets.append(f'<texture name="tex" type="2d" file="{geom.texture}"/>')
        assets.append('<material name="mat" texture="tex" reflectance="0" specular="0.2" shininess="0.1"/>')
        visual_look = 'material="mat"'
    else:
        visual_look = f'rgba="{UNTEXTURED_RGBA}"'
    pieces = sorted(geom.path.glob("model_collision_*.obj"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    geoms = []
    for i, (p, mass) in enumerate(zip(pieces, masses)):
        assets.append(f'<mesh name="col{i}" file="{p}"/>')
        geoms.append(f'<geom name="col{i}" type="mesh" mesh="col{i}" pos="{offset}" group="0" mass="{mass:.6f}" '
                     f'friction="{OBJECT_FRICTION}" condim="4" solimp="0.95 0.99 0.001" solref="0.004 1" rgba="1 0 0 1"/>')
    r = float(np.linalg.norm(geom.extents[:2]) / 2)
    h = geom.extents[2] / 2
    return f"""<mujoco model="{geom.folder}">
  <asset>
    {chr(10).join('    ' + a for a in assets).strip()}
  </asset>
  <worldbody>
    <body>
      <body name="object">
        <geom name="visual" type="mesh" mesh="visual" pos="{offset}" group="1" contype="0" conaffinity="0" {visual_look}/>
        {chr(10).join('        ' + g for g in geoms).strip()}
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 {-h:.5f}" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 {h:.5f}" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="{r:.5f} 0 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
"""


def build_object(name: str):
    """GSO folder -> robosuite MujocoXMLObject (named 'obj'). The MJCF is written to the cache so
    robosuite can parse it; mesh paths in it are absolute."""
    from robosuite.models.objects import MujocoXMLObject

    geom = load_geometry(name)
    xml = object_mjcf(geom)
    key = hashlib.sha1(xml.encode()).hexdigest()[:10]
    xml_path = ensure_writable_dir(CACHE_DIR / "mjcf") / f"{geom.folder}.{key}.xml"
    if not xml_path.exists():
        fd, tmp = tempfile.mkstemp(dir=xml_path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(xml)
        os.replace(tmp, xml_path)
    obj = MujocoXMLObject(str(xml_path), name="obj", joints=[dict(type="free", damping="0.0005")],
                          obj_type="all", duplicate_collision_geoms=False)
    return obj, geom


# ---------------------------------------------------------------------------------------------
# Environment (paper Sec. V "Task"): Panda, OSC_POSITION at 20 Hz, one fixed RGB camera
# ---------------------------------------------------------------------------------------------

CONTROL_HZ = 20
TABLE_TOP_Z = 0.8            # robosuite TableArena offset: the table surface height (m)
LIFT_SUCCESS_M = 0.10        # success: object raised >= 10 cm above where it rested
HORIZON = 200                # steps (10 s); scripted successes take ~100 (DESIGN.md)
CAMERA_NAME = "dvk_cam"
START_EEF = (-0.20, 0.0, 1.13)  # gripper start: behind the object and above the tallest one
# Looks at a point 12 cm above the table centre from the front-right, slightly wide, so the whole
# episode (approach from above, object lifted 15 cm) stays in view with little background.
CAMERA_POS = (0.42, 0.14, 1.18)
CAMERA_TARGET = (0.0, 0.0, TABLE_TOP_Z + 0.13)
CAMERA_FOVY = 45.0


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (w x y z) that looks from pos at target (camera looks along -z)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)  # columns = camera axes in world
    w = math.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def camera_spec() -> dict:
    return dict(name=CAMERA_NAME, pos=list(CAMERA_POS), target=list(CAMERA_TARGET), fovy=CAMERA_FOVY)


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])  # w x y z


def _quiet_robosuite():
    for name in ("robosuite", "robosuite_logs"):
        logging.getLogger(name).setLevel(logging.ERROR)


def make_env(name: str, image_size: int = 128, render: bool = True, seed: int = 0):
    """The one place an environment is created. render=False skips the camera (the expert's
    success sweep does not need images)."""
    _quiet_robosuite()
    import robosuite  # noqa: F401  (after MUJOCO_GL is set)
    from robosuite.controllers import load_part_controller_config
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    _quiet_robosuite()
    # OSC_POSITION wraps as a composite config in robosuite 1.5; the part config alone fails.
    part = load_part_controller_config(default_controller="OSC_POSITION")
    controller = refactor_composite_controller_config(part, "Panda", ["right"])
    return GraspLiftEnv(object_name=name, robots="Panda", controller_configs=controller,
                        use_camera_obs=render, has_renderer=False, has_offscreen_renderer=render,
                        camera_names=CAMERA_NAME, camera_heights=image_size, camera_widths=image_size,
                        control_freq=CONTROL_HZ, horizon=HORIZON, ignore_done=True, hard_reset=False,
                        seed=seed)


def _grasp_lift_env_class():
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.tasks import ManipulationTask

    class _GraspLiftEnv(ManipulationEnv):
        """Grasp the object and lift it. The object is placed at the table centre with a yaw and
        a small xy offset chosen by the caller through set_next_placement() before reset()."""

        def __init__(self, object_name: str, **kwargs):
            self.object_name = object_name
            self.table_full_size = (0.8, 0.8, 0.05)
            self.table_offset = np.array((0.0, 0.0, TABLE_TOP_Z))
            self.next_yaw, self.next_xy = 0.0, np.zeros(2)
            self.geometry = None
            super().__init__(**kwargs)
            self._raise_start_pose()

        def _raise_start_pose(self):
            """Start with the gripper above and behind the object: robosuite's default pose puts
            the fingers at z=1.01, into the top of tall objects (pitcher, coffee maker). Solved
            once by damped least squares on the arm joints, keeping the hand's orientation."""
            import mujoco

            robot = self.robots[0]
            m, d = self.sim.model._model, mujoco.MjData(self.sim.model._model)
            d.qpos[:] = self.sim.data.qpos
            qidx = np.asarray(robot._ref_joint_pos_indexes)
            didx = np.asarray(robot._ref_joint_vel_indexes)
            site = robot.eef_site_id["right"]
            mujoco.mj_forward(m, d)
            goal_pos, goal_rot = np.asarray(START_EEF), d.site_xmat[site].reshape(3, 3).copy()
            jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            for _ in range(200):
                mujoco.mj_forward(m, d)
                err_p = goal_pos - d.site_xpos[site]
                R = d.site_xmat[site].reshape(3, 3)
                err_r = 0.5 * sum(np.cross(R[:, i], goal_rot[:, i]) for i in range(3))
                if np.linalg.norm(err_p) < 1e-4 and np.linalg.norm(err_r) < 1e-3:
                    break
                mujoco.mj_jacSite(m, d, jacp, jacr, site)
                J = np.vstack([jacp[:, didx], jacr[:, didx]])
                e = np.concatenate([err_p, err_r])
                d.qpos[qidx] += J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
            robot.init_qpos = d.qpos[qidx].copy()

        def set_next_placement(self, yaw: float, xy=(0.0, 0.0)):
            self.next_yaw, self.next_xy = float(yaw), np.asarray(xy, dtype=float)

        def _load_model(self):
            super()._load_model()
            robot = self.robots[0].robot_model
            robot.set_base_xpos(robot.base_xpos_offset["table"](self.table_full_size[0]))
            arena = TableArena(table_full_size=self.table_full_size, table_friction=(1.0, 5e-3, 1e-4),
                               table_offset=self.table_offset)
            arena.set_origin([0, 0, 0])
            arena.set_camera(CAMERA_NAME, CAMERA_POS, look_at_quat(CAMERA_POS, CAMERA_TARGET),
                             camera_attribs={"fovy": str(CAMERA_FOVY)})
            self.obj, self.geometry = build_object(self.object_name)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=self.obj)
            # Fast rendering (DESIGN.md): no multisampling and no reflections, ~4x cheaper per frame.
            root = self.model.root
            visual = root.find("visual")
            if visual is None:
                import xml.etree.ElementTree as ET
                visual = ET.SubElement(root, "visual")
            quality = visual.find("quality")
            if quality is None:
                import xml.etree.ElementTree as ET
                quality = ET.SubElement(visual, "quality")
            quality.set("offsamples", "0")
            for mat in root.iter("material"):
                mat.set("reflectance", "0")

        def _setup_references(self):
            super()._setup_references()
            self.obj_body_id = self.sim.model.body_name2id(self.obj.root_body)

        def _reset_internal(self):
            super()._reset_internal()
            xy = self.table_offset[:2] + self.next_xy
            # 2 mm above the table so the object settles instead of starting in penetration
            z = TABLE_TOP_Z + self.geometry.extents[2] / 2 + 0.002
            self.sim.data.set_joint_qpos(self.obj.joints[0], np.concatenate([[xy[0], xy[1], z], yaw_quat(self.next_yaw)]))
            self.sim.forward()
            self.rest_z = z

        def reward(self, action=None):
            return float(self._check_success())

        def _check_success(self):
            return bool(self.sim.data.body_xpos[self.obj_body_id][2] - self.rest_z >= LIFT_SUCCESS_M)

        # --- privileged state, for the scripted expert and the tests only (the policy never sees it)
        def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
            return (np.array(self.sim.data.body_xpos[self.obj_body_id]),
                    np.array(self.sim.data.body_xquat[self.obj_body_id]))

    return _GraspLiftEnv


class _LazyEnvClass:
    """robosuite is imported on first use, so `python 0X_... --help` and the pure-numpy parts stay fast."""
    _cls = None

    def __call__(self, *args, **kwargs):
        if _LazyEnvClass._cls is None:
            _LazyEnvClass._cls = _grasp_lift_env_class()
        return _LazyEnvClass._cls(*args, **kwargs)


GraspLiftEnv = _LazyEnvClass()


def proprio_from_obs(obs: dict) -> np.ndarray:
    """Policy's proprioception (Sec. V): eef position (3), eef quaternion (4), gripper qpos (2)."""
    return np.concatenate([obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]]).astype(np.float32)


PROPRIO_DIM = 9


def image_from_obs(obs: dict) -> np.ndarray:
    """The one place images are flipped upright (MuJoCo renders with OpenGL's bottom-left origin)."""
    return np.ascontiguousarray(obs[f"{CAMERA_NAME}_image"][::-1])


# ---------------------------------------------------------------------------------------------
# Scripted expert (stands in for the paper's spacemouse teleoperation, Sec. V "Demonstrations")
# ---------------------------------------------------------------------------------------------
# The gripper cannot rotate under OSC_POSITION: its fingers always close along world y. So the
# expert picks, per object yaw, a point on the handle where the solid between the fingers is thin
# enough, the fingers' descent and closing corridors are free, and the palm clears the object
# (DESIGN.md "Grasping with a fixed-yaw gripper"). It also picks how far to open the gripper: a
# narrow opening lets one finger slip into a handle loop where a wide one would land on the mug.

# Handle region per training object, in the object's recentred frame (m): sign of the handle's
# side along the object x axis and the |x| beyond which the handle starts (from the hull voxels).
GRASP_HANDLES = {
    "ACE_Coffee_Mug_Kristen_16_oz_cup": (+1, 0.038),
    "Cole_Hardware_Mug_Classic_Blue": (+1, 0.050),
    "Threshold_Porcelain_Coffee_Mug_All_Over_Bead_White": (-1, 0.040),
    "Room_Essentials_Mug_White_Yellow": (+1, 0.040),
    "Chefmate_8_Frypan": (+1, 0.070),
    "Craftsman_Grip_Screwdriver_Phillips_Cushion": (+1, 0.020),
}
VOXEL_M = 0.0025                 # voxel side for the grasp search (DESIGN.md: 2.5 mm)
# Panda gripper collision geometry relative to the eef site, measured from the MJCF meshes
# (x along the pads' width, y the closing axis, z up); used to check a grasp before trying it.
PAD_X, PAD_Z = (-0.0095, 0.0085), (-0.0055, 0.0125)   # finger pad window that squeezes the solid
FINGER_X = (-0.0095, 0.0085)     # finger width along x that must find free space (the pads')
FINGER_LOW = (-0.008, 0.024, 0.009)    # lower finger: z from, z to, free thickness along y
FINGER_HIGH = (0.024, 0.080, 0.012)    # upper finger up to the hand
HAND_X = (-0.046, 0.023)
HAND_CENTRE = (0.080, 0.082)     # |y| <= 0.080: the hand's bottom is 8.2 cm above the eef ...
HAND_ENDS = (0.106, 0.027)       # ... and its ends (0.080 < |y| <= 0.106) reach down to 2.7 cm
GRIP_LEVELS = np.round(np.arange(-1.0, 0.41, 0.2), 2)   # robosuite gripper command levels (speed 0.2)


def grip_gap(level: float) -> float:
    """Inner gap between the Panda finger pads at a gripper command level (-1 open .. 1 closed)."""
    return 2 * 0.02 * (1 - level) - 0.001


def voxelize(geom: ObjectGeometry, res: float = VOXEL_M) -> np.ndarray:
    """Centres (P x 3, recentred object frame) of voxels inside any convex collision piece."""
    lo = -geom.extents / 2 - res
    n = np.ceil((geom.extents + 2 * res) / res).astype(int)
    axes = [lo[i] + res * (np.arange(n[i]) + 0.5) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = np.zeros(len(pts), dtype=bool)
    for hull in geom.hulls:
        planes = _hull_planes(hull)
        inside |= (pts @ planes[:, :3].T + planes[:, 3] <= 1e-6).all(1)
    return pts[inside]


def _hull_planes(v: np.ndarray) -> np.ndarray:
    """Outward half-space planes (n, d: n.x + d <= 0 inside) of a convex point set."""
    from scipy.spatial import ConvexHull

    return ConvexHull(v).equations


@dataclass
class Grasp:
    point: np.ndarray      # 3, eef target in world axes, relative to the object's centre
    level: float           # gripper opening command before closing
    thickness: float       # solid between the pads along y (m)
    clearance: float       # spare gap between the open pads and that solid, per side (m)


def _gripper_hits(rel: np.ndarray, gap: float, a: float, b: float) -> bool:
    """Does the open gripper (pads `gap` apart, centred at 0) or its closing sweep onto the solid
    [a, b] touch any voxel? rel: P x 3 voxel centres relative to the eef target."""
    x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
    ay = np.abs(y)
    fingers_x = (x >= FINGER_X[0]) & (x <= FINGER_X[1])
    inner = gap / 2
    for z0, z1, thick in (FINGER_LOW, FINGER_HIGH):
        band = fingers_x & (z >= z0) & (z <= z1)
        # the finger itself, from its open position outwards
        if (band & (ay >= inner) & (ay <= inner + thick)).any():
            return True
        # what the finger sweeps while closing: anything between it and the grasped solid
        if (band & (ay < inner) & ((y < a) | (y > b))).any():
            return True
    hand_x = (x >= HAND_X[0]) & (x <= HAND_X[1])
    if (hand_x & (ay <= HAND_CENTRE[0]) & (z >= HAND_CENTRE[1])).any():
        return True
    return bool((hand_x & (ay > HAND_CENTRE[0]) & (ay <= HAND_ENDS[0]) & (z >= HAND_ENDS[1])).any())


def grasp_candidates(solid_obj: np.ndarray, handle: tuple[int, float], yaw: float,
                     res: float = VOXEL_M) -> list[Grasp]:
    """All feasible top-down grasps of the handle at this yaw, best first.
    A candidate is a pad centre (x, z) on a 5 mm lattice over the handle voxels, the solid segment
    [a, b] along y that the pads would squeeze there, and an opening level whose fingers and
    closing sweep touch nothing else and whose hand clears the object."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pts = solid_obj @ R.T                                   # P x 3, world axes, object-centred
    side, start = handle
    in_handle = side * solid_obj[:, 0] > start
    bottom = solid_obj[:, 2].min() - res / 2
    out = []
    keys = np.unique(np.round(pts[in_handle][:, [0, 2]] / (2 * res)).astype(int), axis=0)
    for kx, kz in keys:
        x, z = kx * 2 * res, kz * 2 * res
        if z + FINGER_LOW[0] < bottom + 0.002:             # fingertips must stay above the table
            continue
        win = ((pts[:, 0] - x >= PAD_X[0]) & (pts[:, 0] - x <= PAD_X[1])
               & (pts[:, 2] - z >= PAD_Z[0]) & (pts[:, 2] - z <= PAD_Z[1]))
        ys = np.unique(np.round(pts[win, 1] / res).astype(int))
        for seg in np.split(ys, np.where(np.diff(ys) > 1)[0] + 1):
            if len(seg) == 0:
                continue
            a, b = seg[0] * res - res / 2, seg[-1] * res + res / 2
            seg_pts = win & (pts[:, 1] >= a) & (pts[:, 1] <= b)
            if not in_handle[seg_pts].all():                # handle only, not the body behind it
                continue
            t, mid = b - a, (a + b) / 2
            rel = pts - [x, mid, z]
            for level in GRIP_LEVELS:
                gap = grip_gap(level)
                if t < 0.005 or gap < t + 0.006:
                    continue
                if _gripper_hits(rel, gap, a - mid, b - mid):
                    continue
                out.append(Grasp(np.array([x, mid, z]), float(level), float(t), float((gap - t) / 2)))
    # Best first: the thinnest solid (a bar the pads can squeeze), room for the fingers, low
    # on the handle (the pads embrace more of it).
    out.sort(key=lambda gr: (round(gr.thickness / res), -min(gr.clearance, 0.008), gr.point[2]))
    return out


class ScriptedExpert:
    """Privileged waypoint expert: above the grasp point -> descend -> close -> lift.

    It sees the object's pose and geometry (the policy never does) and it may *rehearse*: it tries
    its best few grasp candidates in the simulator, with the camera off, and keeps the first that
    lifts the object, then the episode is replayed with the camera on. MuJoCo is deterministic,
    so the replay is the rehearsal. noise=True picks among the best grasps at random and jitters the
    waypoints by a few mm, so the demonstrations are diverse (the paper's human demos are)."""

    def __init__(self, env, rng: np.random.Generator, noise: bool = True, tries: int = 6):
        self.env, self.rng, self.noise, self.tries = env, rng, noise, tries
        geom = env.geometry
        if geom.folder not in GRASP_HANDLES:
            raise DVKError(f"the scripted expert has no handle for {geom.folder!r}; "
                           f"training objects: {', '.join(TRAINING_OBJECTS)}")
        self.handle = GRASP_HANDLES[geom.folder]
        self.solid = voxelize(geom)

    def plan(self, yaw: float, xy=(0.0, 0.0)) -> Grasp | None:
        """Reset the env to (yaw, xy) and return a grasp that lifted the object in rehearsal
        (the env is left reset and ready to replay it), or None if no candidate lifted it."""
        grasps = grasp_candidates(self.solid, self.handle, yaw)
        order = []  # distinct candidates only: another level, or a point >= 6 mm away
        for i, g in enumerate(grasps):
            if all(g.level != grasps[j].level or np.linalg.norm(g.point - grasps[j].point) >= 0.006 for j in order):
                order.append(i)
        if self.noise:  # diversity: the best three in random order first
            head = order[:3]
            self.rng.shuffle(head)
            order = head + order[3:]
        jitter = self.rng.uniform(-0.002, 0.002, 3) * [1, 1, 0.5] if self.noise else np.zeros(3)
        hover = 0.10 + (self.rng.uniform(0.0, 0.03) if self.noise else 0.0)
        set_camera(self.env, False)
        try:
            for i in order[: self.tries]:
                self.env.set_next_placement(yaw, xy)
                obs = self.env.reset()
                self.start(grasps[i], jitter, hover)
                for _ in range(HORIZON):
                    obs, _, _, _ = self.env.step(self.act(obs))
                    if self.env._check_success():
                        self.env.set_next_placement(yaw, xy)
                        self.jitter_used, self.hover_used = jitter, hover
                        return grasps[i]
        finally:
            set_camera(self.env, True)
        return None

    def start(self, grasp: Grasp, jitter=np.zeros(3), hover: float = 0.10) -> None:
        """Begin an episode from a freshly reset env with this grasp."""
        obj_pos, _ = self.env.object_pose()
        self.grasp, self.jitter, self.hover_h = grasp, np.asarray(jitter), hover
        self.target = obj_pos + grasp.point + self.jitter
        self.hover = self.target + [0, 0, hover]
        self.phase, self.t_phase, self.grip_cmd = "open", 0, 0.0

    def act(self, obs: dict) -> np.ndarray:
        eef = obs["robot0_eef_pos"]
        self.t_phase += 1
        grip, goal = 0.0, eef
        if self.phase == "open":            # set the opening level while moving above the grasp point
            goal = self.hover
            if self.grip_cmd > self.grasp.level + 1e-6:
                grip, self.grip_cmd = -1.0, self.grip_cmd - 0.2
            elif self.grip_cmd < self.grasp.level - 1e-6:
                grip, self.grip_cmd = 1.0, self.grip_cmd + 0.2
            if np.linalg.norm(self.hover - eef) < 0.01 and abs(self.grip_cmd - self.grasp.level) < 1e-6:
                self._next("descend")
        elif self.phase == "descend":
            goal = self.target
            if np.linalg.norm(self.target - eef) < 0.004 or self.t_phase > 40:
                self._next("close")
        elif self.phase == "close":
            goal, grip = self.target, 1.0
            if self.t_phase >= 14:
                self._next("lift")
        elif self.phase == "lift":
            goal, grip = self.target + [0, 0, 0.17], 1.0
        speed = 0.25 if self.phase == "descend" else 0.6   # slow near the object
        delta = np.clip((goal - eef) / 0.05 * 1.5, -speed, speed)  # OSC_POSITION: 1.0 = 5 cm
        return np.concatenate([delta, [grip]]).astype(np.float32)

    def _next(self, phase: str):
        self.phase, self.t_phase = phase, 0


def set_camera(env, on: bool) -> None:
    """Switch the camera observable (the render, ~3/4 of a step's cost) on or off."""
    if env.use_camera_obs:
        env.modify_observable(f"{CAMERA_NAME}_image", "enabled", on)
