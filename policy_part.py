"""Policy part of DVK, shared by 04_train_bc.py and 05_evaluate.py (to be merged into common.py).

  input      the policy's state: DVK keypoints K(I) (2m numbers) + proprioception s (paper Sec. IV
             "Policy Learning"), offline from stage-02 features or live from camera images
  heads      the MLP policy pi(s, K(I)) with its normalisation statistics inside
  policy.pt  save / load of everything evaluation needs
  harness    closed-loop rollouts of several environments in lockstep: one batched ViT call per
             control step; the scripted expert can stand in as the policy (harness check)
"""
from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import common as C

# --- policy input: K(I) + s ------------------------------------------------------------------


def references_digest(refs) -> str:
    """Short fingerprint of a reference set F (m x 384), stored with the policy."""
    a = np.ascontiguousarray(np.asarray(refs, dtype=np.float32))
    return hashlib.sha1(a.tobytes()).hexdigest()[:12]


def policy_input(keypoints, proprio) -> torch.Tensor:
    """keypoints T x m x 2 in [-1, 1], proprio T x 9 -> the policy's input T x (2m + 9)."""
    kp = torch.as_tensor(keypoints, dtype=torch.float32)
    s = torch.as_tensor(proprio, dtype=torch.float32)
    return torch.cat([kp.flatten(1), s], dim=1)


class DVKEncoder:
    """Images -> K(I): the frozen ViT's last-block keys, then for each reference f_k the patch of
    highest cosine similarity (C.keypoints_from_keys). One call = one batched ViT forward pass."""

    name = "dvk"

    def __init__(self, backbone: str, references, vit_image_size: int, weights=None, dtype=torch.bfloat16):
        self.model, self.info = C.load_vit(backbone, weights, dtype=dtype)
        self.references = torch.as_tensor(np.asarray(references, dtype=np.float32))   # m x 384
        self.image_size, self.dtype, self.seconds, self.calls = vit_image_size, dtype, 0.0, 0

    def __call__(self, images_uint8: np.ndarray) -> torch.Tensor:
        t = time.perf_counter()
        keys, _ = C.extract_features(self.model, images_uint8, self.image_size, batch_size=len(images_uint8),
                                     dtype=self.dtype, progress=False)             # B x N x N x 384
        kp = C.keypoints_from_keys(keys, self.references)                          # B x m x 2
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return kp

    @staticmethod
    def offline(features: dict, references) -> torch.Tensor:
        """The same K(I) from stage 02's saved keys (T x N x N x 384): no ViT call."""
        return C.keypoints_from_keys(features["keys"], references)                 # T x m x 2


ENCODERS = {"dvk": DVKEncoder}     # a later issue adds image encoders (ResNet + spatial softmax)


# --- heads -------------------------------------------------------------------------------------


class MLPPolicy(nn.Module):
    """pi(s, K(I)) -> a: an MLP on the standardised input; actions (dx, dy, dz, grip) come out
    unnormalised (they already lie in [-1, 1]); the input mean/std are buffers of the module, so
    they travel with the weights."""

    def __init__(self, in_dim: int, out_dim: int = 4, hidden=(1024, 1024)):
        super().__init__()
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        layers, d = [], in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.net = nn.Sequential(*layers, nn.Linear(d, out_dim))

    def set_normalisation(self, x: torch.Tensor) -> None:
        """Standardise with the training set's statistics (constant inputs keep std 1)."""
        std = x.std(0)
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x):                                   # B x in_dim -> B x 4
        return self.net((x - self.in_mean) / self.in_std)


HEADS = {"mlp": MLPPolicy}


# --- policy.pt -------------------------------------------------------------------------------


def save_policy(path: Path, model: nn.Module, meta: dict) -> None:
    """weights + meta (head, hidden, in_dim, references m x 384, backbone, vit_image_size,
    camera_image_size, config, ...) in one torch file, written beside its name, then renamed."""
    path = Path(path)
    C.ensure_writable_dir(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".pt.tmp")
    os.close(fd)
    try:
        torch.save({"state_dict": model.state_dict(), **meta}, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_policy(path: Path, what_to_run: str):
    """(model in eval mode, meta dict); a missing file names the command that makes it."""
    path = Path(path)
    if not path.exists():
        raise C.DVKError(f"{path} not found; train a policy first: `{what_to_run}`")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        model = HEADS[blob["head"]](blob["in_dim"], 4, tuple(blob["hidden"]))
        model.load_state_dict(blob["state_dict"])
    except Exception as e:
        raise C.DVKError(f"{path} is not a policy written by 04_train_bc.py ({type(e).__name__}); retrain it")
    return model.eval(), blob


# --- closed-loop harness (paper Sec. V "Evaluation") -------------------------------------------


@dataclass
class Rollout:
    yaw_deg: float
    success: bool = False
    steps: int = 0
    error: str | None = None
    frames: list = field(default_factory=list)      # recorded rollouts: H x W x 3 uint8 per step
    keypoints: list = field(default_factory=list)   # recorded rollouts: m x 2 per step


class DVKPolicy:
    """The trained policy in the loop: images of all active envs -> ONE batched ViT call -> K(I)
    -> MLP -> actions."""
    needs_images = True

    def __init__(self, model, encoder: DVKEncoder):
        self.model, self.encoder = model, encoder

    def reset(self, slot, env, yaw):
        pass

    def begin(self, slot, env, obs):
        pass

    @torch.inference_mode()
    def act(self, obs_list, slots):
        images = np.stack([C.image_from_obs(o) for o in obs_list])                 # B x H x W x 3
        kp = self.encoder(images)                                                  # B x m x 2
        s = np.stack([C.proprio_from_obs(o) for o in obs_list])                    # B x 9
        a = self.model(policy_input(kp, s)).clamp(-1, 1)                           # B x 4
        return a.numpy(), kp.numpy()


class ExpertPolicy:
    """The scripted expert as the policy (noise off, up to `tries` rehearsed grasps, as the ceiling
    sweep of 01_collect_demos.py --ceiling): before each rollout it rehearses in the rollout's own
    env (camera off), then the harness resets the env and the chosen plan is executed step by step
    through the same loop as a learned policy. Same yaws -> same successes as the ceiling."""
    needs_images = False

    def __init__(self, envs, tries: int = 6):
        self.experts = [C.ScriptedExpert(e, np.random.default_rng(0), noise=False, tries=tries) for e in envs]
        self.idle = [True] * len(envs)

    def reset(self, slot, env, yaw):
        self.plan = getattr(self, "plan", {})
        self.plan[slot] = self.experts[slot].plan(math.radians(yaw))[0]            # None: no grasp lifted it

    def begin(self, slot, env, obs):
        self.idle[slot] = self.plan[slot] is None
        if not self.idle[slot]:
            self.experts[slot].start(self.plan[slot])

    def act(self, obs_list, slots):
        acts = [np.array([0, 0, 0, -1], np.float32) if self.idle[i] else self.experts[i].act(o)
                for o, i in zip(obs_list, slots)]
        return np.stack(acts), None


def even_yaws(n: int) -> list[float]:
    """n yaws swept evenly over 360 deg (paper Sec. V: 50 rollouts rotating the object), as the
    expert ceiling sweep: 0, 360/n, ..."""
    return [float(y) for y in np.arange(n) * 360.0 / n]


def run_lockstep(envs, policy, yaws_deg, horizon: int, record: int = 0, bar=None) -> list[Rollout]:
    """Roll out one episode per yaw, len(envs) at a time in lockstep: at each control step the
    active envs' observations go to the policy together (one batched ViT call), then every env
    steps. A rollout ends at success or after `horizon` steps. An exception in one env's reset or
    step ends only that rollout (its error is kept). record: how many first rollouts keep frames."""
    out = []
    for c in range(0, len(yaws_deg), len(envs)):
        chunk = [Rollout(y) for y in yaws_deg[c:c + len(envs)]]
        obs, live = {}, []
        for i, r in enumerate(chunk):
            try:
                policy.reset(i, envs[i], r.yaw_deg)
                envs[i].set_next_placement(math.radians(r.yaw_deg))
                obs[i] = envs[i].reset()
                policy.begin(i, envs[i], obs[i])
                live.append(i)
            except Exception as e:                      # noqa: BLE001 (one rollout's crash)
                r.error = f"{type(e).__name__}: {e}"
        for _ in range(horizon):
            if not live:
                break
            actions, kps = policy.act([obs[i] for i in live], live)               # B x 4, B x m x 2
            still = []
            for j, i in enumerate(live):
                r = chunk[i]
                if c + i < record:
                    r.frames.append(C.image_from_obs(obs[i]))
                    if kps is not None:
                        r.keypoints.append(kps[j])
                try:
                    obs[i], _, _, _ = envs[i].step(actions[j])
                    r.steps += 1
                    r.success = bool(envs[i]._check_success())
                except Exception as e:                  # noqa: BLE001
                    r.error = f"{type(e).__name__}: {e}"
                    continue
                if not r.success:
                    still.append(i)
            if bar is not None:
                bar.update(len(live))
            live = still
        out += chunk
    return out
