"""The behaviour-cloning recipe (issue: BC that learns the expert): Wilson intervals, the privileged
state of state-mlp, the grip decision and action chunks of the MLP head, temporal ensembling,
DART noise in the env, and one trained policy that lifts in the closed loop.

    python -m pytest -q tests/test_bc_recipe.py
"""
import importlib.util
import json
import math

import numpy as np
import pytest
import torch

import common as C
from conftest import ROOT, run_script as run, user_error


def stage(n):
    spec = importlib.util.spec_from_file_location(f"stage{n}", ROOT / {4: "04_train_bc.py", 5: "05_evaluate.py"}[n])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_wilson_on_planted_counts():
    """Textbook 95% Wilson score intervals (z = 1.96)."""
    for (k, n), (lo, hi) in {(0, 10): (0.0, 0.2775), (5, 10): (0.2366, 0.7634), (10, 10): (0.7225, 1.0),
                             (6, 36): (0.0787, 0.3189), (8, 20): (0.2188, 0.6134)}.items():
        assert C.wilson(k, n) == pytest.approx((lo, hi), abs=1e-4), (k, n)
    assert C.wilson(0, 0) == (0.0, 1.0)
    assert C.fmt_rate(6, 36) == "6/36 = 17% [8-32]"


def test_newcombe_delta_interval_on_planted_counts():
    """05's delta chart: 8/10 - 5/10 = +30 pp, Newcombe's interval from the two Wilson intervals."""
    a, b = C.Rate(np.array([0.8]), 8, 10), C.Rate(np.array([0.5]), 5, 10)
    d, lo, hi = C.delta_interval(a, b)
    assert d == pytest.approx(30.0)
    assert lo == pytest.approx(100 * (0.3 - math.hypot(0.8 - 0.4902, 0.7634 - 0.5)), abs=0.05)
    assert hi == pytest.approx(100 * (0.3 + math.hypot(0.9433 - 0.8, 0.5 - 0.2366)), abs=0.05)
    assert lo < 0 < d < hi                          # 8/10 vs 5/10 is not a lead


def test_object_state_reads_yaw_xy_and_which_object():
    yaw = math.radians(90)
    pose = np.array([[0.01, -0.02, 0.9, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]])
    st = C.object_state(pose, "b", ["a", "b", "c"])
    assert st.shape == (1, 7)
    assert st[0].tolist() == pytest.approx([1.0, 0.0, 0.01, -0.02, 0.0, 1.0, 0.0], abs=1e-6)
    assert C.object_state(pose, "unseen", ["a", "b", "c"])[0, 4:].tolist() == [0, 0, 0]   # test object: no one-hot


def test_object_frame_state_reads_the_hand_as_the_object_sees_it():
    """stateobj-mlp: the hand 5 cm along world +y and 10 cm above an object turned 90 deg is 5 cm
    along the object's own x; moved 13 cm and turned a further 60 deg together, hand and object
    read the same object-frame offset (what a pinch after a push shares with one from the start)."""
    def pose_at(xy, yaw_deg):
        a = math.radians(yaw_deg)
        return np.array([[*xy, 0.9, math.cos(a / 2), 0, 0, math.sin(a / 2)]])
    st = C.object_state(pose_at((0.01, -0.02), 90), "b", ["a", "b", "c"], hand=[0.01, 0.03, 1.0])
    assert st.shape == (1, 10)
    assert st[0, :7].tolist() == pytest.approx([1.0, 0.0, 0.01, -0.02, 0.0, 1.0, 0.0], abs=1e-6)
    assert st[0, 7:].tolist() == pytest.approx([0.05, 0.0, 0.1], abs=1e-6)
    rot = math.radians(60)
    offset = np.array([0.0, 0.05])                                    # the hand from the object, world
    turned = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]]) @ offset
    moved = C.object_state(pose_at((0.14, -0.02), 150), "b", ["a", "b", "c"], hand=[0.14 + turned[0], -0.02 + turned[1], 1.0])
    assert moved[0, 7:].tolist() == pytest.approx(st[0, 7:].tolist(), abs=1e-6)
    assert moved[0, 2:4].tolist() != pytest.approx(st[0, 2:4].tolist())   # the absolute pose did move


def test_misread_pose_shifts_the_yaw_and_xy_state_mlp_reads():
    """tests/diagnose_rollouts.py --yaw-noise / --xy-noise: the pose of a real placed object, read
    through MisreadPose, gives object_state the yaw + d_yaw and the xy + d_xy, and the sim is untouched."""
    diag = diagnosis_tool("diagnose_rollouts")
    env = C.make_env("Mug D", 64, render=False)
    try:
        env.set_next_placement(math.radians(100))
        env.reset()
        true = C.object_state(np.concatenate(env.object_pose()), "x", ["x"])[0]
        seen = C.object_state(np.concatenate(diag.MisreadPose(env, math.radians(-130), [0.004, -0.003]).object_pose()), "x", ["x"])[0]
        yaw = lambda st: math.degrees(math.atan2(st[0], st[1]))                             # noqa: E731
        assert (yaw(seen) - yaw(true) + 180) % 360 - 180 == pytest.approx(-130, abs=1e-3)
        assert (seen[2:4] - true[2:4]).tolist() == pytest.approx([0.004, -0.003], abs=1e-6)
        assert C.object_state(np.concatenate(env.object_pose()), "x", ["x"])[0].tolist() == true.tolist()
    finally:
        env.close()


def diagnosis_tool(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pose_probe_recovers_a_planted_pose_and_object():
    """tests/probe_keypoints.py's PoseProbe: keypoints that are a planted function of the pose plus an
    offset per object -> on held-out rows the yaw to < 3 deg, the xy to < 1.5 mm and every object right."""
    rng = np.random.default_rng(0)
    E, m = 600, 10
    yaw, xy, obj = rng.uniform(-np.pi, np.pi, E), rng.uniform(-0.01, 0.01, (E, 2)), rng.integers(0, 3, E)
    pose = np.column_stack([np.sin(yaw), np.cos(yaw), xy])                             # E x 4
    kp = np.tanh(pose * [1, 1, 40, 40] @ rng.normal(0, 0.5, (4, 2 * m)) + rng.normal(0, 1, (3, 2 * m))[obj])
    kp = kp + rng.normal(0, 0.002, kp.shape)                                           # E x 2m, in [-1, 1]
    torch.manual_seed(0)
    probe = diagnosis_tool("probe_keypoints")
    net = probe.PoseProbe(kp[:500], pose[:500], obj[:500], 3)
    read, which = net(kp[500:])
    assert np.median(probe.yaw_error_deg(read, pose[500:])) < 3.0
    assert np.median(1000 * np.linalg.norm(read[:, 2:] - pose[500:, 2:], axis=1)) < 1.5
    assert (which == obj[500:]).all()


def test_grasp_points_are_where_each_demo_first_closes():
    """probe_keypoints.grasp_points: the eef xyz at each episode's first close command (grip > 0.5),
    the episode's last frame where it never closes."""
    actions = np.zeros((7, 4)); actions[[2, 3], 3] = 1.0; actions[1, 3] = 0.4        # episode 0: frames 0-4
    proprio = np.arange(7 * 9, dtype=float).reshape(7, 9)                             # episode 1: frames 5-6
    g = diagnosis_tool("probe_keypoints").grasp_points(actions, proprio, np.array([0, 5, 7]))
    assert g.tolist() == [proprio[2, :3].tolist(), proprio[6, :3].tolist()]


def test_first_frame_probe_reads_a_demo_placement_live(chain):
    """--pose-probe: fitted on the tiny chain's stage-02 keys, the probe run on K(I_0) of a LIVE render of
    a demo's own placement reads that demo's pose (a fitted point: within 4 deg and 2 mm) and object, so
    the live first frame gives the keypoints stage 02 saved; MisreadPose then names that object."""
    diag = diagnosis_tool("diagnose_rollouts")
    folders = [C.folder_name(n) for n in ("Mug D", "Screwdriver")]
    torch.manual_seed(0)
    probe = diag.FirstFrameProbe(chain["features"], chain["demos"], folders)
    demo = C.load_demos(chain["demos"], "Screwdriver")
    env = C.make_env("Screwdriver", probe.image_size, render=True, camera=probe.camera)
    try:
        d_yaw, d_xy, folder = probe.misreading(env, math.degrees(demo["yaw"][1]), demo["xy"][1])
    finally:
        env.close()
    assert abs(math.degrees(d_yaw)) < 4.0 and 1000 * np.linalg.norm(d_xy) < 2.0, (math.degrees(d_yaw), d_xy)
    assert folder == folders[1]
    assert diag.MisreadPose(env, d_yaw, d_xy, folder).geometry.folder == folders[1]


def test_chunk_targets_stay_inside_their_episode():
    Y = torch.arange(5, dtype=torch.float32)[:, None].repeat(1, 4)               # frames 0..4, episodes [0,3), [3,5)
    Yc = C.chunk_targets(Y, np.array([0, 3, 5]), 3)
    assert Yc[:, :, 0].tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]


def test_history_is_the_change_over_the_last_steps_inside_an_episode():
    S = torch.arange(5, dtype=torch.float32)[:, None].repeat(1, 9) ** 2          # frames 0..4, episodes [0,3), [3,5)
    H = C.with_history(S, np.array([0, 3, 5]), 3, C.HISTORY_OF["proprio"])        # T x 27
    assert H.shape == (5, 27) and torch.equal(H[:, :9], S)
    assert H[:, 9].tolist() == [0, 1, 3, 0, 7]                                     # s_t - s_(t-1), not across episodes
    assert H[:, 18].tolist() == [0, 1, 4, 0, 7]                                    # s_t - s_(t-2)
    G = C.with_history(S, np.array([0, 3, 5]), 3)                                  # the gripper's 2 joints only
    assert G.shape == (5, 13) and torch.equal(G[:, 9:11], H[:, [16, 17]]) and torch.equal(G[:, 11:], H[:, [25, 26]])
    assert torch.equal(C.with_history(S, np.array([0, 5]), 1), S)


@pytest.mark.parametrize("history_of", ["gripper", "proprio"])
def test_live_history_equals_the_offline_history(history_of):
    """04 trains on with_history(proprio) of the recorded frames; 05's LivePolicy builds the same
    rows step by step from the live observations: equal actions on the same states."""
    env = C.make_env("Mug D", 64, render=False)
    drive = np.random.default_rng(0).uniform(-0.5, 0.5, (12, 4)) * [1, 1, 1, 0] + [0, 0, 0, 1]  # arm moves, fingers close
    spec = dict(encoder="state", head="mlp", hidden=[32], grip="mse", chunk=1, history=3, history_of=history_of,
                state_dim=5)
    torch.manual_seed(0)
    model = C.BCPolicy(spec).eval()
    live = C.LivePolicy(model, None, [env.geometry.folder])
    env.set_next_placement(0.3)
    obs = env.reset()
    live.reset(0, env, 0.0)
    proprio, poses, live_actions = [], [], []
    for action in drive:
        proprio.append(C.proprio_from_obs(obs))
        poses.append(np.concatenate(env.object_pose()))
        live_actions.append(live.act([obs], [0])[0][0])
        obs, *_ = env.step(action)
    env.close()
    S = C.with_history(torch.as_tensor(np.stack(proprio)), np.array([0, 12]), 3, C.HISTORY_OF[history_of])
    X = C.object_state(np.stack(poses), env.geometry.folder, [env.geometry.folder])
    with torch.inference_mode():
        offline = model.act(X, S)[0].clamp(-1, 1)
        offline[:, 3] = offline[:, 3].round()
    assert np.abs(np.stack(live_actions) - offline.numpy()).max() < 1e-6
    assert np.abs(S[1:, 9:].numpy()).max() > 1e-3                                    # the arm moved: history is not all zeros


def test_grip_head_is_a_three_way_decision():
    """grip='ce': the head's grip is the argmax of open/hold/close, trained by cross-entropy; it
    learns a grip that a regression would average to 0.3 (-> hold) from 70 % close, 30 % hold."""
    torch.manual_seed(0)
    head = C.MLPHead(1, hidden=(16,), grip="ce", chunk=2)
    x = torch.zeros(100, 1)
    a = torch.zeros(100, 2, 4)
    a[:70, :, 3] = 1.0
    opt = torch.optim.Adam(head.parameters(), 1e-2)
    for _ in range(200):
        opt.zero_grad()
        head.loss(x, a.flatten(1)).backward()
        opt.step()
    out, _ = head.act(x[:1])
    assert out.shape == (1, 2, 4) and out[0, :, 3].tolist() == [1.0, 1.0]
    mse = C.MLPHead(1, hidden=(16,))
    assert mse.act(x[:1])[0].shape == (1, 4)                                     # the paper's head: one action


def test_temporal_ensembling_weights_the_older_predictions_first():
    spec = dict(encoder="state", head="mlp", hidden=[8], state_dim=2, chunk=3)
    pol = C.LivePolicy(C.BCPolicy(spec))
    pol.count[0], pol.chunks[0] = 0, []
    first = pol.ensemble(torch.tensor([[[1.0] * 4, [2.0] * 4, [3.0] * 4]]), [0])
    assert first.tolist() == [[1.0] * 4]
    second = pol.ensemble(torch.tensor([[[5.0] * 4, [6.0] * 4, [7.0] * 4]]), [0])  # step 1: 2.0 (old), 5.0 (new)
    w = math.exp(-pol.ENSEMBLE_M)
    assert second[0, 0].item() == pytest.approx((2.0 + w * 5.0) / (1 + w))


@pytest.mark.parametrize("m, expected", [(0.0, [1.0, 3.5, 6.0]), (-50.0, [1.0, 5.0, 9.0]),
                                         (50.0, [1.0, 2.0, 3.0])])
def test_ensembling_weight_m_alike_newest_or_oldest(m, expected):
    """05 --ensemble-m: m = 0 averages every chunk's prediction for the step, a large negative m
    executes the newest chunk's, a large positive one the oldest's (open loop on one chunk)."""
    spec = dict(encoder="state", head="mlp", hidden=[8], state_dim=2, chunk=3)
    pol = C.LivePolicy(C.BCPolicy(spec), ensemble_m=m)
    pol.count[0], pol.chunks[0] = 0, []
    chunks = [[1.0, 2.0, 3.0], [5.0, 6.0, 7.0], [9.0, 10.0, 11.0]]     # predicted at steps 0, 1, 2
    got = [pol.ensemble(torch.tensor([[[v] * 4 for v in c]]), [0])[0, 0].item() for c in chunks]
    assert got == pytest.approx(expected, abs=1e-6)        # step 2: 3.0, 6.0 and 9.0 predicted for it
    assert C.LivePolicy(C.BCPolicy(spec)).ensemble_m == C.LivePolicy.ENSEMBLE_M


def test_low_pass_smooths_the_hand_per_rollout_and_spares_the_grip():
    """05 --smooth b: the executed hand motion is b * the last one + (1 - b) * the policy's, per env
    slot; the grip passes as given, and a new rollout (reset) starts from the policy's own action."""
    pol = C.LivePolicy(C.BCPolicy(dict(encoder="state", head="mlp", hidden=[8], state_dim=2)), smooth=0.75)
    env = C.make_env("Mug D", render=False)
    for slot in (0, 1):
        pol.reset(slot, env, 0.0)
    steps = [torch.tensor([[1.0, 0.0, -1.0, 1.0], [0.0, 0.0, 0.0, -1.0]]),
             torch.tensor([[0.0, 1.0, 1.0, -1.0], [0.5, 0.5, 0.5, 1.0]])]
    first, second = (pol.low_pass(a, [0, 1]) for a in steps)
    assert torch.equal(first, steps[0])                                  # nothing to smooth against yet
    assert second[0].tolist() == pytest.approx([0.75, 0.25, -0.5, -1.0])  # 0.75 * last + 0.25 * new; grip as given
    assert second[1].tolist() == pytest.approx([0.125, 0.125, 0.125, 1.0])
    pol.reset(0, env, 0.0)
    assert torch.equal(pol.low_pass(steps[1], [0])[0], steps[1][0])     # a new rollout: no memory
    env.close()


def test_seed_ensemble_acts_as_its_members_mean_and_refuses_another_recipe():
    """05 --ensemble: several seeds' policies as one, each step the mean of the members' actions
    (chunks too, before the temporal ensembling); its record names every member; a member of
    another recipe (another chunk size, other training objects) or an RNN head fails in one line."""
    spec = dict(encoder="state", head="mlp", hidden=[8], state_dim=2, chunk=3)
    members = []
    for s in range(3):
        torch.manual_seed(s)
        members.append((C.BCPolicy(dict(spec, seed=s)).eval(),
                        dict(encoder="state", train_objects=["a"], record=dict(digest=f"d{s}", epoch=10 * s))))
    ens = C.SeedEnsemble(members)
    obs, proprio = torch.randn(2, 2), torch.randn(2, 9)
    each = torch.stack([m.act(obs, proprio)[0] for m, _ in members])                 # 3 x B x K x 4
    got = ens.act(obs, proprio)[0]
    assert got.shape == (2, 3, 4) and torch.allclose(got, (each[0] + each[1] + each[2]) / 3)
    assert all((got - e).abs().max() > 1e-3 for e in each)                          # not any one member's
    assert ens.meta["record"]["members"] == ["d0", "d1", "d2"] and ens.meta["record"]["epoch"] == [0, 10, 20]
    assert ens.meta["record"]["digest"] not in ("d0", "d1", "d2") and C.SeedEnsemble(members[:2]).meta["record"]["digest"] != ens.meta["record"]["digest"]
    other_chunk = (C.BCPolicy(dict(spec, chunk=5)).eval(), members[0][1])
    with pytest.raises(C.DVKError, match="member 3 differs from the first in spec"):
        C.SeedEnsemble(members + [other_chunk])
    with pytest.raises(C.DVKError, match="differs from the first in train_objects"):
        C.SeedEnsemble(members + [(members[0][0], dict(members[0][1], train_objects=["b"]))])
    rnn = C.BCPolicy(dict(encoder="state", head="rnn", state_dim=2, rnn_hidden=8, rnn_layers=1, gmm_modes=2, seq_len=4))
    with pytest.raises(C.DVKError, match="MLP heads"):
        C.SeedEnsemble([(rnn, members[0][1])] * 2)


def test_seed_ensemble_of_one_policy_rolls_out_as_that_policy():
    """In the closed loop (LivePolicy, state input, no camera) an ensemble of two copies of one
    policy executes exactly that policy's actions, step for step, at each yaw."""
    torch.manual_seed(0)
    model = C.BCPolicy(dict(encoder="state", head="mlp", hidden=[16], state_dim=4 + 1, chunk=2)).eval()
    meta = dict(encoder="state", train_objects=[C.folder_name("Mug D")], record=dict(digest="x", epoch=1))
    ens = C.SeedEnsemble([(model, meta), (model, meta)])
    executed = []
    for policy in (C.make_live_policy(model, meta), C.make_live_policy(ens, ens.meta)):
        acts, act = [], policy.act
        policy.act = lambda obs, slots: (lambda out: acts.append(out[0].copy()) or out)(act(obs, slots))
        env = C.make_env("Mug D", render=False)
        try:
            rs = C.run_lockstep([env], policy, [0.0, 90.0], 25)
        finally:
            env.close()
        assert all(r.error is None for r in rs)
        executed.append(np.concatenate(acts))                                    # steps x 4
    assert executed[0].shape == (50, 4) and np.abs(executed[0][:, :3]).max() > 0.01   # it moves the hand
    assert np.array_equal(executed[0], executed[1])


def test_dart_noise_moves_the_hand_repeatably_and_spares_the_closing_grip():
    """DART: the same seed perturbs the hand the same way, another seed otherwise; a closing grip is
    spared, unless --dart-turn is on and the expert is turning the object (its closed fingers hold nothing)."""
    env = C.make_env("Mug D", render=False)
    try:
        def trajectory(noise, seed, grip=-1.0):
            env.action_noise, env.noise_seed = noise, seed
            env.set_next_placement(0.0)
            env.reset()
            for _ in range(5):
                obs, *_ = env.step(np.array([0.3, 0.0, 0.0, grip]))
            return obs["robot0_eef_pos"].copy()
        clean, a, b, c = trajectory(0, 0), trajectory(0.2, 1), trajectory(0.2, 1), trajectory(0.2, 2)
        assert np.allclose(a, b) and np.linalg.norm(a - clean) > 1e-3 and np.linalg.norm(a - c) > 1e-3
        assert np.allclose(trajectory(0.2, 1, grip=1.0), trajectory(0, 0, grip=1.0))    # closing: no noise
        env.dart_turn, env.turning = True, False                                        # --dart-turn, not turning
        assert np.allclose(trajectory(0.2, 1, grip=1.0), trajectory(0, 0, grip=1.0))
        env.turning = True                                                              # the closed gripper turns
        turned = trajectory(0.2, 1, grip=1.0)
        assert np.linalg.norm(turned - trajectory(0, 0, grip=1.0)) > 1e-3 and np.allclose(turned, trajectory(0.2, 1, grip=1.0))
    finally:
        env.close()


def test_state_mlp_trained_on_four_mug_demos_lifts_in_the_closed_loop(tmp_path):
    """CI-budget end-to-end: 6 Mug D demos (32 px camera, unused), state-mlp trained by stage 04 with
    the grip decision and action chunks (30 x 100 steps of a 256-256 MLP, no rollout checks, last
    epoch kept), rolled out closed loop at the demos' yaws through the evaluation harness: at
    least one lift. (The plain MSE recipe, 1024-1024 x 15 epochs on 4 demos: 0 of 4, measured.)"""
    demos, runs = tmp_path / "demos", tmp_path / "runs"
    run("01_collect_demos.py", "--objects", "Mug D", "--demos", 6, "--image-size", 32, "--out", demos)
    run("04_train_bc.py", "--preset", "cpu", "--encoder", "state", "--objects", "Mug D", "--demos", demos,
        "--runs", runs, "--epochs", 30, "--hidden", 256, 256, "--grip", "ce", "--chunk", 10, "--eval-rollouts", 0)
    model, meta = C.load_policy(runs / "inter_state-mlp_s0" / "policy.pt", "04")
    yaws = [math.degrees(y) % 360 for y in np.load(demos / "Room_Essentials_Mug_White_Yellow.npz")["yaw"]]
    envs = [C.make_env("Mug D", render=False, seed=i) for i in range(2)]
    try:
        rollouts = C.run_lockstep(envs, C.make_live_policy(model, meta), yaws, C.HORIZON)
    finally:
        for e in envs:
            e.close()
    assert all(r.error is None for r in rollouts)
    assert sum(r.success for r in rollouts) >= 1, [(r.yaw_deg, r.steps) for r in rollouts]


def _roll_state_policy(model, meta, yaw_deg: float, steps: int, move_at: int | None = None):
    """A privileged-state policy closed loop on Mug D for `steps` steps (the object moved 5 cm along x
    by hand before step move_at): the states it read (object_state with the hand, T x (7 + n)), its
    proprio (T x 9) and its executed actions (T x 4)."""
    env, policy = C.make_env("Mug D", render=False), C.make_live_policy(model, meta)
    rows, proprio, executed = [], [], []
    try:
        policy.reset(0, env, yaw_deg)
        env.set_next_placement(math.radians(yaw_deg))
        obs = env.reset()
        for t in range(steps):
            if t == move_at:
                pos, quat = env.object_pose()
                env.sim.data.set_joint_qpos(env.obj.joints[0], np.concatenate([pos + [0.05, 0, 0], quat]))
                env.sim.forward()
            rows.append(C.object_state(np.concatenate(env.object_pose()), C.folder_name("Mug D"), meta["train_objects"],
                                       obs["robot0_eef_pos"])[0])
            proprio.append(C.proprio_from_obs(obs))
            a, _ = policy.act([obs], [0])
            executed.append(a[0])
            obs, *_ = env.step(a[0])
    finally:
        env.close()
    return torch.stack(rows), torch.as_tensor(np.stack(proprio)), np.stack(executed)


def _offline_actions(model, X, S) -> torch.Tensor:
    """The policy's raw output on offline rows, one row at a time as the loop calls it: T x 4."""
    with torch.inference_mode():
        return torch.cat([model.act(X[t:t + 1], S[t:t + 1])[0] for t in range(len(X))])


def test_state_mlp_beside_its_first_pose_acts_live_as_on_its_offline_rows(tiny_demos, tmp_path):
    """04 --encoder state --first-frame: each row is the object's pose beside its episode's first
    pose (where a push began, which the pose during the push no longer shows). In the closed loop
    the LivePolicy keeps the rollout's first pose: on Mug D, moved 5 cm by hand half way through, the
    actions it executes equal the policy's on the offline rows built from the rollout's recorded
    poses (object_state, with_first_frame), step for step; 'only' stays a one-line error."""
    runs = tmp_path / "runs"
    run("04_train_bc.py", "--preset", "tiny", "--encoder", "state", "--first-frame", "--demos", tiny_demos[0],
        "--runs", runs, "--eval-rollouts", 0, "--epochs", 2)
    model, meta = C.load_policy(runs / "inter_state-mlp_s0" / "policy.pt", "04")
    assert meta["spec"]["first_frame"] == "beside" and meta["spec"]["state_dim"] == 2 * (4 + len(meta["train_objects"]))
    rows, S, executed = _roll_state_policy(model, meta, 30.0, 30, move_at=15)   # the object moves: its first pose stays
    X = rows[:, :-3]                                                                              # T x D: no hand offset
    D = X.shape[1]
    X = C.with_first_frame(X, np.array([0, len(X)]))                                              # T x 2D
    assert not torch.allclose(X[-1, :D], X[-1, D:]) and torch.equal(X[-1, D:], X[0, :D])
    offline = _offline_actions(model, X, S).clamp(-1, 1)
    offline[:, 3] = offline[:, 3].round()
    assert np.allclose(offline.numpy(), executed, atol=1e-6)
    line = user_error("04_train_bc.py", "--preset", "tiny", "--encoder", "state", "--first-frame", "only",
                      "--demos", tiny_demos[0], "--runs", runs)
    assert "--first-frame" in line and "only" in line


def test_action_frame_object_trains_on_rotated_targets_and_rotates_back_live(tiny_demos, tmp_path):
    """--action-frame object (stateobj-mlp): 04's targets are each row's hand motion turned into its
    object's frame (a planted +x world motion of an object at yaw 90 deg reads -y), and in the closed
    loop on Mug D at yaw 120 deg the LivePolicy executes the policy's output turned back by the yaw it
    reads: its executed (dx, dy) is the offline output rotated by 120 deg, step for step, and not the
    output itself. On an image encoder (no yaw to read) it is a one-line error."""
    planted = C.action_frame(torch.tensor([[1.0, 0.0, 0.3, 1.0]]), torch.tensor([[1.0, 0.0]]), to_object=True)
    assert torch.allclose(planted, torch.tensor([[0.0, -1.0, 0.3, 1.0]]), atol=1e-7)
    runs = tmp_path / "runs"
    run("04_train_bc.py", "--preset", "tiny", "--encoder", "state_obj", "--action-frame", "object", "--demos", tiny_demos[0],
        "--runs", runs, "--eval-rollouts", 0, "--epochs", 2)
    model, meta = C.load_policy(runs / "inter_stateobj-mlp_s0" / "policy.pt", "04")
    assert meta["spec"]["action_frame"] == "object"
    X, S, executed = _roll_state_policy(model, meta, 120.0, 20)                                 # T x D
    raw = _offline_actions(model, X, S)
    world = C.action_frame(raw, X[:, :2], to_object=False).clamp(-1, 1)
    assert np.allclose(world[:, :3].numpy(), executed[:, :3], atol=1e-6)
    assert not np.allclose(raw[:, :2].clamp(-1, 1).numpy(), executed[:, :2], atol=1e-3)
    assert abs(math.degrees(math.atan2(X[0, 0], X[0, 1])) - 120.0) < 1.0
    assert "--action-frame" in user_error("04_train_bc.py", "--preset", "tiny", "--encoder", "scratch", "--action-frame", "object",
                                          "--demos", tiny_demos[0], "--runs", runs)


def test_live_keypoints_equal_the_offline_keypoints_04_trained_on(chain):
    """04 computes K(I) offline from stage 02's saved keys (batches of 16); 05 computes it live from
    the frames. With stage 02's default dtype (recorded in the policy, used by the live ViT) they are
    the same on the same frames, whatever the live batch size (1 or 4 envs): the ViT's output for a
    frame does not depend on its batch."""
    demos, feats = chain["demos"], chain["features"]
    model, meta = C.load_policy(chain["runs"] / "inter_dvk-mlp_s0" / "policy.pt", "04")
    assert meta["vit_dtype"] == C.MATMUL_DTYPE_DEFAULT
    folder = C.folder_name("Mug D")
    offline = C.vit_state_offline("dvk", dict(np.load(feats / f"{folder}.npz")), meta["references"].numpy())
    demo = np.load(demos / f"{folder}.npz")
    idx = np.arange(0, len(demo["images"]), 9)[:12]
    obs = [{f"{C.CAMERA_NAME}_image": demo["images"][i][::-1], "robot0_eef_pos": demo["proprio"][i, :3],
            "robot0_eef_quat": demo["proprio"][i, 3:7], "robot0_gripper_qpos": demo["proprio"][i, 7:]} for i in idx]
    policy = C.make_live_policy(model, meta)
    for B in (1, 4):
        live = np.concatenate([policy.act(obs[j:j + B], list(range(B)))[1] for j in range(0, len(obs), B)])
        assert np.array_equal(live.reshape(len(idx), -1), offline[idx].numpy()), B


@pytest.mark.parametrize("mode", C.FIRST_FRAME)
def test_first_frame_state_is_the_same_live_and_offline(chain, mode):
    """04 --first-frame trains on with_first_frame(K(I)): each frame's keypoints beside its episode's
    first frame's ('beside'), or the first frame's in their place ('only'). 05's LivePolicy keeps
    each rollout's first visual state: fed the second demo's frames in order, a policy with that
    input acts as it does on 04's offline rows, frame by frame; with 'only' the ViT sees the first
    frame alone."""
    demos, feats = chain["demos"], chain["features"]
    _, meta = C.load_policy(chain["runs"] / "inter_dvk-mlp_s0" / "policy.pt", "04")
    folder = C.folder_name("Mug D")
    demo = np.load(demos / f"{folder}.npz")
    starts = demo["episode_starts"]
    K = C.vit_state_offline("dvk", dict(np.load(feats / f"{folder}.npz")), meta["references"].numpy())   # T x 2m
    X = C.with_first_frame(K, starts, mode)                                                              # T x 4m or T x 2m
    first = X[starts[1]:starts[2], K.shape[1]:] if mode == "beside" else X[starts[1]:starts[2]]
    assert torch.equal(first, K[starts[1]].expand(starts[2] - starts[1], -1))
    assert not torch.equal(K[starts[1] + 20], K[starts[1]])                         # the arm moved the keypoints
    if mode == "beside":
        assert torch.equal(X[:, :K.shape[1]], K)
    spec = dict(encoder="dvk", head="mlp", hidden=[32], grip="mse", chunk=1, history=1, first_frame=mode,
                state_dim=int(X.shape[1]))
    torch.manual_seed(0)
    model = C.BCPolicy(spec).eval()
    policy = C.make_live_policy(model, meta)
    frames_seen, vit = [], policy.vit
    policy.vit = lambda images: (frames_seen.append(len(images)), vit(images))[1]   # the real ViT, its calls counted
    policy.reset(0, None, 0.0)
    idx = np.arange(starts[1], starts[2], 6)
    live, keypoints = [], []
    for i in idx:
        obs = {f"{C.CAMERA_NAME}_image": demo["images"][i][::-1], "robot0_eef_pos": demo["proprio"][i, :3],
               "robot0_eef_quat": demo["proprio"][i, 3:7], "robot0_gripper_qpos": demo["proprio"][i, 7:]}
        a, kp = policy.act([obs], [0])
        live.append(a[0])
        keypoints.append(kp[0])
    with torch.inference_mode():
        offline = model.act(X[idx], torch.as_tensor(demo["proprio"][idx], dtype=torch.float32))[0].clamp(-1, 1)
        offline[:, 3] = offline[:, 3].round()
    assert np.abs(np.stack(live) - offline.numpy()).max() < 1e-6
    assert sum(frames_seen) == (1 if mode == "only" else len(idx))
    if mode == "only":                                   # the recorded keypoints: the first frame's, every step
        assert np.array_equal(np.stack(keypoints).reshape(len(idx), -1), K[[starts[1]] * len(idx)].numpy())


def test_cls_first_frame_only_acts_live_as_offline(chain):
    """[CLS]-MLP with --first-frame only (the still input of the same ViT's global token, no
    keypoints): 05's LivePolicy runs the ViT on each rollout's first frame alone and then acts, frame
    by frame, as the MLP does on 04's offline rows (the first frame's [CLS] from stage 02)."""
    demos, feats = chain["demos"], chain["features"]
    _, meta = C.load_policy(chain["runs"] / "inter_dvk-mlp_s0" / "policy.pt", "04")
    meta = {**meta, "encoder": "cls", "method": "cls-mlp", "references": torch.zeros(0, 384)}
    folder = C.folder_name("Mug D")
    demo = np.load(demos / f"{folder}.npz")
    starts = demo["episode_starts"]
    X = C.with_first_frame(C.vit_state_offline("cls", dict(np.load(feats / f"{folder}.npz")), None),
                           starts, "only")                                                         # T x 384
    spec = dict(encoder="cls", head="mlp", hidden=[32], grip="mse", chunk=1, history=1, first_frame="only",
                state_dim=int(X.shape[1]))
    torch.manual_seed(0)
    model = C.BCPolicy(spec).eval()
    policy = C.make_live_policy(model, meta)
    frames_seen, vit = [], policy.vit
    policy.vit = lambda images: (frames_seen.append(len(images)), vit(images))[1]
    policy.reset(0, None, 0.0)
    idx = np.arange(starts[1], starts[2], 6)
    live = []
    for i in idx:
        obs = {f"{C.CAMERA_NAME}_image": demo["images"][i][::-1], "robot0_eef_pos": demo["proprio"][i, :3],
               "robot0_eef_quat": demo["proprio"][i, 3:7], "robot0_gripper_qpos": demo["proprio"][i, 7:]}
        a, kp = policy.act([obs], [0])
        assert kp is None                                                       # [CLS] has no keypoints
        live.append(a[0])
    with torch.inference_mode():
        offline = model.act(X[idx], torch.as_tensor(demo["proprio"][idx], dtype=torch.float32))[0].clamp(-1, 1)
        offline[:, 3] = offline[:, 3].round()
    assert sum(frames_seen) == 1
    assert np.abs(np.stack(live) - offline.numpy()).max() < 1e-3       # [CLS] saved as float16 by stage 02


def test_segmentation_names_what_lies_under_known_points():
    """A scene where the answer is known: world points projected into the policy camera (at the
    start: the mug's centre, the arm's base link, a table point; after the hand came down: a
    finger) fall on object, robot, table and gripper in the segmentation, the frame's top-left
    corner (the wall) on background, and a keypoint put on each of those pixels (grid = image side:
    one pixel per patch) gets the same class."""
    from robosuite.utils import camera_utils as CU

    S = 128
    env = C.make_env("Mug D", image_size=S)
    try:
        body = lambda n: env.sim.data.body_xpos[env.sim.model.body_name2id(n)].copy()
        project = lambda p: CU.project_points_from_world_to_camera(
            np.array(p), CU.get_camera_transform_matrix(env.sim, C.CAMERA_NAME, S, S), S, S)
        env.set_next_placement(0.0)
        env.reset()
        start = [env.object_pose()[0] + [0, 0, 0.02], body("robot0_link0"), [0.1, -0.1, C.TABLE_TOP_Z + 0.001]]
        px, seg0 = list(project(start)), C.segment(env, S)
        for _ in range(26):                                    # bring the hand down into the frame
            env.step(np.array([0.5, 0.0, -0.5, -1.0]))
        px.append(project([body("gripper0_right_leftfinger")])[0])
        seg1 = C.segment(env, S)
        assert all(0 < r < S - 1 and 0 < c < S - 1 for r, c in px), px
        got = [seg0[r, c] for r, c in px[:3]] + [seg1[px[3][0], px[3][1]], seg1[2, 2]]
        assert [C.SEG_CLASSES[g] for g in got] == ["object", "robot", "table", "gripper", "background"]
        kp = np.array([[2 * (c + 0.5) / S - 1, 2 * (r + 0.5) / S - 1] for r, c in px[3:] + [(2, 2)]])
        assert C.keypoint_classes(seg1, kp, S).tolist() == [1, 4]
        share = np.bincount(seg0.ravel(), minlength=5) / seg0.size
        assert share.sum() == pytest.approx(1.0) and 0.01 < share[0] < 0.2 and share[3] > 0.3   # mug small, table large
    finally:
        env.close()


def test_rollout_checks_are_saved_and_drawn(chain):
    """The tiny run's one check: lifts k/n per training object with its Wilson interval in
    checks.json, at yaws half a step off 05's, and the curve drawn in checks.png."""
    run_dir = chain["runs"] / "inter_dvk-mlp_s0"
    checks = __import__("json").loads((run_dir / "checks.json").read_text())
    assert checks["kept_epoch"] == 20 and [c["epoch"] for c in checks["checks"]] == [20]
    for obj, (k, n) in checks["checks"][0]["lifts"].items():
        assert n == 1 and k in (0, 1) and checks["checks"][0]["interval"][obj] == pytest.approx(list(C.wilson(k, n)))
    assert (run_dir / "checks.png").stat().st_size > 5000
    assert C.check_yaws(10, 0) == [18.0 + 36 * i for i in range(10)]      # 05 rolls out at 0, 36, ...


def test_keypoint_swap_moves_whole_keypoints_between_rows():
    """common.swap_keypoints (04 --keypoint-swap): each planted keypoint names its row and its
    reference (x = 100 row + k, y = -x). After the swap every keypoint is still its own reference's,
    its x and y come from one row together, a share p of them (less the draws of the row itself)
    from another row, and the same generator seed swaps the same ones."""
    B, m, p = 64, 50, 0.3
    ids = 100 * torch.arange(B)[:, None] + torch.arange(m)                    # B x m
    x = torch.stack([ids, -ids], -1).reshape(B, 2 * m).float()                  # B x 2m
    out = C.swap_keypoints(x, p, torch.Generator().manual_seed(0)).reshape(B, m, 2)
    assert torch.equal(out[..., 1], -out[..., 0])                               # x and y of one row
    assert torch.equal(out[..., 0].long() % 100, torch.arange(m).expand(B, m))  # the same reference
    moved = (out[..., 0].long() // 100 != torch.arange(B)[:, None]).float().mean().item()
    assert abs(moved - p * (1 - 1 / B)) < 0.03, moved
    again = C.swap_keypoints(x, p, torch.Generator().manual_seed(0)).reshape(B, m, 2)
    assert torch.equal(out, again)


def test_keypoint_noise_is_a_fresh_gaussian_of_the_given_std():
    """common.augment_keypoints (04 --keypoint-noise): N(0, std^2) on every coordinate, a new draw per
    call; with std 0 and no swap the batch comes back unchanged."""
    x = torch.linspace(-1, 1, 20).repeat(5000, 1)                                  # B x 2m, every row alike
    gen = torch.Generator().manual_seed(0)
    a, b = C.augment_keypoints(x, gen, keypoint_noise=0.1), C.augment_keypoints(x, gen, keypoint_noise=0.1)
    assert (a - x).std().item() == pytest.approx(0.1, rel=0.02) and abs((a - x).mean().item()) < 0.002
    assert (a - x).std(0).min().item() > 0.095                                     # every coordinate, not a few
    assert not torch.equal(a, b)
    assert torch.equal(C.augment_keypoints(x, gen), x)


def test_keypoint_swap_trains_dvk_and_refuses_other_states(chain, tmp_path):
    """04 --keypoint-swap (with --keypoint-noise and --std-floor) trains the tiny DVK-MLP and records
    all three in the policy's spec (05 runs the policy as any other; the floor is in its in_std); on
    state-mlp, which has no keypoints, each is a one-line error that leaves no run folder behind."""
    common = ["--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
              "--references", chain["features"] / "references.npz", "--runs", tmp_path, "--eval-rollouts", 0]
    run("04_train_bc.py", *common, "--keypoint-swap", 0.2, "--keypoint-noise", 0.05, "--std-floor", 0.125,
        "--name", "swap")
    model, meta = C.load_policy(tmp_path / "swap" / "policy.pt", "04")
    assert meta["spec"]["keypoint_swap"] == 0.2 and meta["spec"]["keypoint_noise"] == 0.05 and meta["epoch"] == 20
    assert meta["spec"]["std_floor"] == 0.125 and model.in_std[:model.z].min() >= 0.125    # the floor travels to 05
    losses = [json.loads(l)["loss"] for l in (tmp_path / "swap" / "train_log.jsonl").read_text().splitlines()]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    line = user_error("04_train_bc.py", *common, "--encoder", "state", "--keypoint-swap", 0.2)
    assert "--keypoint-swap" in line and "state" in line
    assert "--keypoint-noise" in user_error("04_train_bc.py", *common, "--keypoint-noise", -0.1)
    assert "--std-floor" in user_error("04_train_bc.py", *common, "--encoder", "state", "--std-floor", 0.125)
    assert not (tmp_path / "inter_state-mlp_s0").exists()                     # refused before any run folder


def test_std_floor_caps_how_far_a_flickering_keypoint_is_scaled_up():
    """BCPolicy.set_normalisation with --std-floor 0.125 (one patch of a 16 x 16 grid): a keypoint
    coordinate that moves one patch in 1 of 60 demos (std 0.016) is divided by 0.125, not by its std
    (which would make that one patch a jump of 7.6 standard units); one that follows the object over
    the image keeps its own std, one that never moves keeps 1 (as without the floor), and the proprio
    its own std, however small."""
    g = torch.Generator().manual_seed(0)
    flicker = torch.zeros(60)
    flicker[7] = 0.125                                                        # one demo, one patch
    moving = torch.rand(60, generator=g) * 1.6 - 0.8                          # the object's keypoint
    states = torch.stack([flicker, moving, torch.full((60,), 0.3)], 1)        # 60 x 3: + one that never moves
    proprio = torch.rand(60, C.PROPRIO_DIM, generator=g) * 1e-3               # std ~3e-4
    spec = {"encoder": "dvk", "head": "mlp", "state_dim": 3, "hidden": [8]}
    plain, floored = C.BCPolicy(spec), C.BCPolicy({**spec, "std_floor": 0.125})
    plain.set_normalisation(states, proprio)
    floored.set_normalisation(states, proprio)
    assert abs(float(plain.in_std[0]) - 0.125 / 60 ** 0.5) < 1e-3 and float(floored.in_std[0]) == 0.125
    jump = lambda model: float((states[7, 0] - model.in_mean[0]) / model.in_std[0])
    assert abs(jump(plain) - 7.6) < 0.2 and abs(jump(floored) - 0.98) < 0.02
    assert torch.equal(plain.in_std[1:], floored.in_std[1:])       # the moving and the still keypoint, the proprio
    assert float(floored.in_std[2]) == 1.0 and float(floored.in_std[3:].max()) < 1e-3
    assert C.std_floor("dvk", 0) == {} and C.std_floor("dvk_sub", 0.125) == {"std_floor": 0.125}
    for encoder, floor in (("state", 0.125), ("cls", 0.125), ("dvk", -0.1), ("dvk", 2.0)):
        with pytest.raises(C.DVKError, match="--std-floor"):
            C.std_floor(encoder, floor)


def test_jittered_first_frames_stay_in_the_episodes_first_n():
    """common.jittered_first_frames (04 --first-frame-jitter): every row's drawn frame lies among its own
    episode's first n frames (an episode shorter than n: among its frames), each of them drawn (4000
    rows, all offsets seen, about equally often), repeatably per seed; n = 1 is the first frame itself."""
    starts = np.array([0, 5, 7, 20])                                         # episodes of 5, 2 and 13 frames
    idx = torch.arange(20).repeat(200)                                       # 4000 rows
    first = C.episode_first_frames(starts)[idx]
    drawn = C.jittered_first_frames(idx, starts, 3, torch.Generator().manual_seed(0))
    offset = drawn - first
    assert set(offset[first == 0].tolist()) == {0, 1, 2} and set(offset[first == 7].tolist()) == {0, 1, 2}
    assert set(offset[first == 5].tolist()) == {0, 1}                        # the 2-frame episode
    assert abs(float((offset[first == 7] == 2).float().mean()) - 1 / 3) < 0.03
    assert torch.equal(drawn, C.jittered_first_frames(idx, starts, 3, torch.Generator().manual_seed(0)))
    assert torch.equal(C.jittered_first_frames(idx, starts, 1, torch.Generator().manual_seed(1)), first)


def test_first_frame_only_trains_and_rolls_out(chain, tmp_path):
    """04 --first-frame only (with --visual-bottleneck 8 and --first-frame-jitter 3) trains the tiny
    DVK-MLP on K(I_0) alone (its input is 2m wide, as the plain policy's, squeezed to 8 numbers before
    the head), records all three in its spec and runs its rollout check in the real env; on state-mlp,
    which has no frozen-ViT state, either is a one-line error that leaves no run folder, and so is a
    jitter without --first-frame."""
    common = ["--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
              "--references", chain["features"] / "references.npz", "--runs", tmp_path]
    run("04_train_bc.py", *common, "--first-frame", "only", "--visual-bottleneck", 8, "--first-frame-jitter", 3,
        "--name", "first")
    model, meta = C.load_policy(tmp_path / "first" / "policy.pt", "04")
    m = len(meta["references"])
    assert meta["spec"]["first_frame"] == "only" and meta["spec"]["state_dim"] == 2 * m
    assert meta["spec"]["first_frame_jitter"] == 3
    assert meta["spec"]["visual_bottleneck"] == 8 and model.bottleneck[0].in_features == 2 * m
    assert model.head.net[0].in_features == 8 + C.PROPRIO_DIM                    # the head sees 8 visual numbers
    assert meta["selection"]["lifts"] and meta["epoch"] == 20                  # the check ran closed loop
    line = user_error("04_train_bc.py", *common, "--encoder", "state", "--first-frame", "only")
    assert "--first-frame" in line and "state" in line
    assert "--visual-bottleneck" in user_error("04_train_bc.py", *common, "--encoder", "state", "--visual-bottleneck", 8)
    assert "--first-frame-jitter" in user_error("04_train_bc.py", *common, "--first-frame-jitter", 3)   # no --first-frame
    assert not (tmp_path / "inter_state-mlp_s0").exists()


def test_weight_decay_shrinks_weights_that_get_no_gradient():
    """common.make_optimizer: with --weight-decay WD it is AdamW, whose decoupled decay multiplies a
    weight by (1 - lr WD) every step even where the loss gives it no gradient (Adam's own step is then
    0); without it the paper's Adam, which leaves such a weight where it is."""
    for wd, factor in ((0.5, (1 - 1e-2 * 0.5) ** 10), (0.0, 1.0)):
        w = torch.nn.Parameter(torch.full((3,), 2.0))
        opt = C.make_optimizer([w], 1e-2, wd)
        for _ in range(10):
            opt.zero_grad()
            (0.0 * w).sum().backward()
            opt.step()
        assert type(opt) is (torch.optim.AdamW if wd else torch.optim.Adam)
        assert torch.allclose(w.detach(), torch.full((3,), 2.0 * factor), rtol=1e-6), (wd, w)


def test_weight_decay_trains_smaller_weights(chain, tmp_path):
    """04 --weight-decay trains the tiny DVK-MLP (seed 0, as the chain's own policy) to smaller weights
    than the chain's run without it, records the rate in the policy's config, and a negative rate is
    a one-line error that leaves no run folder."""
    common = ["--preset", "tiny", "--demos", chain["demos"], "--features", chain["features"],
              "--references", chain["features"] / "references.npz", "--runs", tmp_path, "--eval-rollouts", 0]
    run("04_train_bc.py", *common, "--weight-decay", 5, "--name", "wd")
    decayed, meta = C.load_policy(tmp_path / "wd" / "policy.pt", "04")
    plain, plain_meta = C.load_policy(chain["runs"] / "inter_dvk-mlp_s0" / "policy.pt", "04")
    assert meta["config"]["weight_decay"] == 5 and "weight_decay" not in plain_meta["config"]
    norm = lambda model: sum(float((p.detach() ** 2).sum()) for p in model.head.parameters()) ** 0.5
    assert norm(decayed) < 0.7 * norm(plain), (norm(decayed), norm(plain))
    losses = [json.loads(l)["loss"] for l in (tmp_path / "wd" / "train_log.jsonl").read_text().splitlines()]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    assert "--weight-decay" in user_error("04_train_bc.py", *common, "--weight-decay", -1, "--name", "bad")
    assert not (tmp_path / "bad").exists()


def test_diagnosis_placements_at_the_demos_and_at_the_centre(tiny_demos):
    """diagnose_rollouts.placements: 05's even yaws at the centre; with a demos folder each demo's own
    yaw and xy; with --centre the same yaws with the xy set to the centre (the 1 cm test)."""
    tool = diagnosis_tool("diagnose_rollouts")
    demos, _ = tiny_demos
    demo = C.load_demos(demos, "Mug D")
    even = tool.placements("Mug D", 4)
    assert [y for y, _ in even] == list(C.even_yaws(4)) and all(xy == (0.0, 0.0) for _, xy in even)
    own, centre = tool.placements("Mug D", 2, demos), tool.placements("Mug D", 2, demos, centre=True)
    assert [y for y, _ in own] == [y for y, _ in centre] == pytest.approx(list(np.degrees(demo["yaw"][:2]) % 360))
    assert np.allclose([xy for _, xy in own], demo["xy"][:2]) and np.abs(demo["xy"][:2]).max() > 0
    assert all(xy == (0.0, 0.0) for _, xy in centre)


def test_diagnosis_splits_the_miss_along_the_closing_axis():
    """diagnose_rollouts.hand_to_target on a planted hand path: at the close, the hand's distance to the
    expert's point and its x, y (closing axis) and z parts; a rollout that never closed reports its
    nearest approach instead."""
    tool = diagnosis_tool("diagnose_rollouts")
    target = np.array([0.10, 0.00, 0.80])
    eef = np.array([[0.10, 0.00, 1.00], [0.13, -0.04, 0.85], [0.103, 0.004, 0.802], [0.10, 0.00, 0.95]])   # 4 steps
    assert tool.hand_to_target(eef, target, 1) == ", 71 mm from the expert's point (x +30, y -40, z +50)"
    assert tool.hand_to_target(eef, target, None) == "; nearest at step 2, 5 mm from the expert's point (x +3, y +4, z +2)"


def test_diagnosis_sums_the_misses_up_over_policies():
    """diagnose_rollouts.miss_summary on planted outcomes of two objects: per object and in all, the lifts
    with their interval and the lifts, the misses that closed and those that never closed, each with the
    median |x|, |y| and z of the hand against the expert's point."""
    tool = diagnosis_tool("diagnose_rollouts")
    outcomes = [("Pan", True, True, np.array([2.0, -4.0, 1.0])), ("Pan", False, True, np.array([-30.0, 20.0, 5.0])),
                ("Pan", False, True, np.array([10.0, -40.0, 7.0])), ("Pan", False, False, np.array([1.0, 3.0, -2.0])),
                ("Mug D", True, True, np.array([0.0, 1.0, 0.0]))]
    pan, mug, everything = tool.miss_summary(outcomes)
    assert pan.split() == ("Pan: lifts 1/4 = 25% [5-70]; 1 lifts (median |x| 2, |y| 4, z +1 mm); "
                           "2 misses that closed (median |x| 20, |y| 30, z +6 mm); "
                           "1 misses that never closed (median |x| 1, |y| 3, z -2 mm)").split()
    assert mug.split()[:4] == ["Mug", "D:", "lifts", "1/1"] and "0 misses that closed (-)" in mug
    assert everything.split()[:3] == ["all:", "lifts", "2/5"]


def test_diagnosis_tells_a_slip_from_a_hand_that_never_rises():
    """diagnose_rollouts.close_dynamics on planted steps: the z velocity into the close, the steps until the
    hand is 5 mm up with the fingers' gap then, and the gap at the end (a wall that slipped out: ~0); a hand
    that holds and never rises says so; miss_summary counts both kinds beside the expert's rollouts."""
    tool = diagnosis_tool("diagnose_rollouts")
    z = np.array([0.90, 0.86, 0.84, 0.84, 0.84, 0.842, 0.844, 0.85, 0.86])            # closes at step 2, 6 mm up at 7
    eef = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)
    grip = np.array([0.0, 0.0, 1, 1, 1, 1, 1, 1, 1])
    slip = tool.close_dynamics(eef, grip, np.array([.04, .04, .04, .03, .02, .018, .016, .012, .002]), tool.first_close(grip))
    assert slip == pytest.approx(dict(descent=-20.0, wait=5, at_rise=12.0, final=2.0, reopen=False))
    flat = np.stack([np.zeros_like(z), np.zeros_like(z), np.minimum(z, 0.84)], 1)   # at rest at 0.84 from step 1 on
    held = tool.close_dynamics(flat, grip, np.full(len(z), 0.024), 2)
    assert held["wait"] is None and held["at_rise"] is None and held["final"] == pytest.approx(24.0)
    assert tool.close_dynamics(eef, np.zeros(len(z)), np.zeros(len(z)), tool.first_close(np.zeros(len(z)))) is None
    outcomes = [("Pan", False, True, np.zeros(3), slip), ("Pan", False, True, np.zeros(3), held)]
    line = tool.miss_summary(outcomes, expert=[("Pan", slip)])[1]
    assert "misses that closed (2): z -10.0 mm/step, 1 never rise, the rest after 5 steps with the fingers at 12 mm, " \
           "1 end with nothing between the fingers, 0 reopen" in line
    assert "the expert (1):" in line and line.startswith(" " * 12)


def test_trace_sets_the_expert_beside_the_policy_step_by_step():
    """diagnose_rollouts --trace: every k-th step, the expert's and the policy's hand in mm, grip and the
    object's yaw on one line; the side whose rollout ended (lifted) is blank after its last step."""
    tool = diagnosis_tool("diagnose_rollouts")
    expert = (np.array([[0.1, -0.02, 0.9], [0.1, -0.02, 0.85], [0.11, 0.0, 0.82]]), np.array([1.0, 1.0, -1.0]),
              np.array([108.0, 108.0, 97.0]))                                        # 3 steps: pushed 11 deg
    policy = (np.array([[0.1, -0.02, 0.9]] * 5), np.ones(5), np.full(5, 108.0))       # 5 steps, never moves
    lines = tool.trace_lines(expert, policy, 2)
    assert len(lines) == 4 and lines[0].split()[0] == "step"                          # header + steps 0, 2, 4
    left, right = lines[2].split("|")
    assert left.split() == ["2", "+110", "+0", "820", "-1.0", "97"] and right.split() == ["+100", "-20", "900", "+1.0", "108"]
    left, right = lines[3].split("|")
    assert left.split() == ["4"] and right.split()[-1] == "108"


def test_top2_margin_is_the_lead_of_the_best_patch():
    """tests/keypoint_shift.top2_margin: per frame and reference, the best patch's cosine similarity
    minus the second best's; planted on one-hot keys where the answer is known."""
    tool = diagnosis_tool("keypoint_shift")
    refs = np.eye(3, 8, dtype=np.float32)                                         # m = 3 references, D = 8
    keys = np.zeros((2, 4, 8), np.float32)                                        # T = 2 frames of P = 4 patches
    keys[:, :, 7] = 1.0                                                           # a component no reference has
    keys[0, 0, 0], keys[0, 1, 0] = 3.0, 1.0                                       # ref 0: cos 0.949 and 0.707
    keys[1, 2, 1] = keys[1, 3, 1] = 2.0                                           # ref 1 on frame 1: a tie
    m = tool.top2_margin(keys, refs)
    assert m.shape == (2, 3)
    assert m[0, 0] == pytest.approx(3 / math.sqrt(10) - 1 / math.sqrt(2), abs=1e-6)
    assert m[1, 1] == pytest.approx(0.0, abs=1e-7) and m[0, 2] == pytest.approx(0.0, abs=1e-7)


def test_compare_arms_pairs_the_seeds_both_ran(tmp_path):
    """tests/compare_arms.py: lifts per seed and object from 05's JSON; the gap to the base arm is taken
    over the seeds and objects both ran only (planted: the base's extra seed 2, its extra object and an
    object it never rolled out are left out) with Newcombe's interval; --seeds narrows the seeds further
    (a seed only one arm ran is a one-line error); files joined by '+' pool one arm's disjoint seeds."""
    tool = diagnosis_tool("compare_arms")

    def results(path, seeds, extra=False):                           # {seed: lifts of 10} for one object
        objects = {"inter/Mug": {"name": "Mug D", "seeds": {str(s): [{"success": i < k} for i in range(10)]
                                                            for s, k in seeds.items()}}}
        if extra:                                                    # a base run with the test objects too
            objects["inter/Hammer"] = {"name": "Hammer", "seeds": {str(s): [{"success": True}] * 20 for s in seeds}}
            objects["inter/Bell"] = {"name": "Bell"}                 # listed, never rolled out
        path.write_text(json.dumps({"objects": objects}))
        return path

    base, arm = results(tmp_path / "base.json", {0: 2, 1: 4, 2: 10}, extra=True), results(tmp_path / "arm.json", {0: 6, 1: 8})
    assert tool.lifts(arm) == {0: {"Mug D": (6, 10)}, 1: {"Mug D": (8, 10)}}
    assert tool.total(tool.lifts(base), [0, 1], ["Mug D"]) == (6, 20)
    out = run("tests/compare_arms.py", base, arm).stdout
    assert "14/20 = 70%" in out and "6/20 = 30%" in out and "+40.0 [+9.0, +61.9]" in out, out
    out = run("tests/compare_arms.py", base, arm, "--seeds", 1, 2).stdout          # seed 1 alone: both ran it
    assert "8/10 = 80%" in out and "4/10 = 40%" in out and "(seeds 1)" in out, out
    assert "share no seed" in user_error("tests/compare_arms.py", base, arm, "--seeds", 2)
    later = results(tmp_path / "arm_s2.json", {2: 3})                             # seed 2 evaluated apart
    out = run("tests/compare_arms.py", base, f"{arm}+{later}").stdout             # joined: seeds 0-2 of both
    assert "17/30 = 57%" in out and "16/30 = 53%" in out and "(seeds 0, 1, 2)" in out and "s2: 3" in out, out
    assert "more than one of its files" in user_error("tests/compare_arms.py", base, f"{arm}+{arm}")


def test_compare_arms_sets_an_ensemble_against_its_members(tmp_path):
    """tests/compare_arms.py on a 05 --ensemble run (planted): the one policy (filed under seed 0, 4
    yaws) against members 0 and 1 pooled (2 yaws each), over every yaw and at the members' yaws only;
    per yaw, how many members lift alone against the ensemble's lift; a member whose digest is not
    the base's policy for that seed is a one-line error."""
    tool = diagnosis_tool("compare_arms")

    def write(path, seeds, digests, **header):                     # seeds: {seed: {yaw: lifted}}
        path.write_text(json.dumps(dict(header, objects={"inter/Mug": {
            "name": "Mug D", "seeds": {str(s): [{"yaw_deg": y, "success": ok} for y, ok in by_yaw.items()]
                                       for s, by_yaw in seeds.items()},
            "policies": {str(s): d for s, d in digests.items()}}})))
        return path

    base = write(tmp_path / "base.json", {0: {0.0: True, 180.0: False}, 1: {0.0: False, 180.0: False}},
                 {0: {"digest": "a"}, 1: {"digest": "b"}})
    ens = write(tmp_path / "ens.json", {0: {0.0: True, 90.0: True, 180.0: True, 270.0: False}},
                {0: {"digest": "ab", "members": ["a", "b"]}}, ensemble=[0, 1])
    out = run("tests/compare_arms.py", base, ens).stdout
    assert "ONE policy averaging seeds [0, 1]" in out and "3/4 = 75%" in out and "1/4 = 25%" in out, out
    assert "at the base's yaws only: 2/2 = 100%" in out and "n=0: 1/1, n=1: 1/1" in out, out
    other = write(tmp_path / "other.json", {0: {0.0: True, 90.0: True}}, {0: {"digest": "xy", "members": ["a", "c"]}},
                  ensemble=[0, 1])
    assert "member 1 is c" in user_error("tests/compare_arms.py", base, other)
    assert tool.yaws_of(base) == {0.0, 180.0}


def test_first_frames_rows_map_to_the_demo_frames():
    """A stage-02 file of each episode's first N frames (02 --first-frames): held_frames names its rows'
    demo frames, feature_rows finds them (a frame not held is a one-line error), and rows_to_frames
    gives every demo frame the row of its episode's frame min(t, N - 1): planted episodes of 4, 2 and 5."""
    starts = np.array([0, 4, 6, 11])
    part = dict(episode_starts=starts, first_frames=np.int64(3))
    assert C.held_frames(part).tolist() == [0, 1, 2, 4, 5, 6, 7, 8]
    assert C.held_frames(dict(episode_starts=starts)).tolist() == list(range(11))
    assert C.feature_rows(part, [4, 8, 0]).tolist() == [3, 7, 0]
    with pytest.raises(C.DVKError, match="not frame 3"):
        C.feature_rows(part, [2, 3])
    rows = torch.arange(8.0)[:, None] * 10                                         # R x 1: row r holds 10 r
    got = C.rows_to_frames(rows, part).flatten().tolist()                          # T
    assert got == [0, 10, 20, 20, 30, 40, 50, 60, 70, 70, 70]
    assert C.rows_to_frames(rows, dict(episode_starts=starts)) is rows


def test_diagnosis_expert_plans_as_the_steady_plan_demos():
    """diagnose_rollouts --steady-plans: the diagnosis's expert chooses as 01 --steady-plans did. On
    the screwdriver at yaw 0 the rehearsal pinches as it lies; after the steady sweep over 4 yaws
    (one turn lifts at all four, tests/test_expert.py) the same expert turns it first, with the
    plan flagged steady; a second policy's expert reuses that sweep."""
    tool = diagnosis_tool("diagnose_rollouts")
    env = C.make_env("Screwdriver", image_size=64, render=False)
    plan, _ = tool.expert_for(env).plan(0.0)
    assert plan is not None and plan.turn == 0.0 and not plan.steady
    expert = tool.expert_for(env, 4)
    menu, choice = expert.steady
    plan, _ = expert.plan(0.0)
    assert plan is not None and plan.steady and plan.turn == menu[choice[0]][2] != 0.0
    assert tool.expert_for(env, 4).steady is expert.steady       # the next policy's expert: no second sweep
    env.close()


def test_turn_outcome_sorts_planted_yaws():
    """diagnose_rollouts.turn_outcome on planted yaws (deg): the expert turned 90 -> 30 (-60); the
    policy's object ends at 36 (came off, within 10), 60 (part way), 91 (not turned), 150 (the wrong
    way); across 0/360 too (350 -> 290 by the expert, 295 by the policy); where the expert pinched
    as it lay, 2 deg of drift is 'not turned' and 20 'turned by the policy'. turn_summary counts the
    lifts per class."""
    tool = diagnosis_tool("diagnose_rollouts")
    sort = tool.turn_outcome
    assert sort(90, True, 30, 36) == "turn yaw, the turn came off"
    assert sort(90, True, 30, 60) == "turn yaw, turned part way"
    assert sort(90, True, 30, 91) == "turn yaw, not turned"
    assert sort(90, True, 30, 150) == "turn yaw, turned the wrong way or too far"
    assert sort(350, True, 290, 295) == "turn yaw, the turn came off"
    assert sort(10, True, 70, 355) == "turn yaw, turned the wrong way or too far"
    assert sort(0, False, 0, 358) == "pinch yaw, not turned"
    assert sort(0, False, 0, 20) == "pinch yaw, turned by the policy"
    outcomes = [("Screwdriver", True, True, None, None, "turn yaw, the turn came off"),
                ("Screwdriver", False, True, None, None, "turn yaw, the turn came off"),
                ("Screwdriver", True, True, None, None, "pinch yaw, not turned"),
                ("Pan", True, True, None, None)]                                  # no yaw outcome: left out
    (line,) = tool.turn_summary(outcomes)
    assert "pinch yaw, not turned 1/1" in line and "the turn came off 1/2" in line


def test_turn_moves_measures_the_object_at_the_last_close():
    """tests/turn_moves.py on two planted episodes: one pinched as it lay (one close, the object
    still), one turned first (closed for the push, opened, closed again) whose object was pushed
    3 cm and 4 cm before its second close: 0 and 5 cm, the turn flagged."""
    tool = diagnosis_tool("turn_moves")
    grip = np.array([-1, -1, 1, 1, -1, -1, 1, 1, 1], float)
    actions = np.zeros((4 + 9, 4))
    actions[:4, 3] = [-1, -1, 1, 1]
    actions[4:, 3] = grip
    pose = np.zeros((13, 7))
    pose[4 + 4:, :2] = [0.03, 0.04]                        # pushed while the gripper was open again
    demo = dict(episode_starts=np.array([0, 4]), actions=actions, object_pose=pose, turn_deg=np.array([0.0, 60.0]))
    moved, turned = tool.moves_at_close(demo)
    assert np.allclose(moved, [0.0, 0.05]) and list(turned) == [False, True]
    demo["episode_starts"] = np.array([0, 4, 13])          # 01's bounds, with the end
    assert np.allclose(tool.moves_at_close(demo)[0], [0.0, 0.05])
