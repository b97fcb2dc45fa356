"""LIBERO demonstrations: one real libero_object episode, generated and read back through the reader."""

import json

import numpy as np
import pytest

from vla_adapter.data import ChunkedDataset, LeRobotDataset, collate, compute_stats
from vla_adapter.data.generate import generate
from vla_adapter.envs.libero import CONTROL_HZ, NUM_SETTLE_STEPS, SUITE_MAX_STEPS, rotate_180


def test_rotation_convention():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(rotate_180(img), img[::-1, ::-1])
    np.testing.assert_array_equal(rotate_180(rotate_180(img)), img)
    assert SUITE_MAX_STEPS["libero_object"] == 280 and NUM_SETTLE_STEPS == 10 and CONTROL_HZ == 20


@pytest.mark.slow
def test_libero_object_generate_and_read_back(tmp_path):
    out = tmp_path / "lo"
    gen = generate("libero_object", 1, out, tasks=[3], resolution=32, fast_render=True, progress=False)
    rec = gen["tasks"]["3"]
    assert rec["attempts"] == 1 and rec["successes"] == 1 and rec["success_rate"] == 1.0
    ds = LeRobotDataset(out)
    assert ds.fps == 20 and ds.num_episodes == 1 and len(ds) == rec["kept_frames"] < SUITE_MAX_STEPS["libero_object"]
    assert ds.episodes[0]["success"] is True and ds.episodes[0]["init_state_index"] == 0
    frame = ds[0]
    assert frame["task"] == "pick up the bbq sauce and place it in the basket"
    assert frame["observation.images.image"].shape == (32, 32, 3) == frame["observation.images.wrist_image"].shape
    assert frame["observation.state"].shape == (8,) and frame["action"].shape == (7,)
    assert frame["observation.environment_state"].shape == (20,)
    es, eef = np.asarray(frame["observation.environment_state"]), np.asarray(frame["observation.state"])[:3]
    assert np.allclose(es[14:17], es[:3] - eef, atol=1e-6) and np.allclose(es[17:], es[7:10] - eef, atol=1e-6)
    assert set(np.unique(ds.action[:, 6])) == {-1.0, 1.0}  # the gripper closes and opens again
    assert ds.action[-1, 6] == -1.0  # the episode shows the release, not only the moment of success
    # upright after the 180 degree rotation: the floor (lighter) fills the bottom of the agent view
    img = frame["observation.images.image"].astype(float)
    assert img[-8:].mean() > img[:4].mean() - 40
    obj, basket = ds.extra["observation.environment_state"][-1, :3], ds.extra["observation.environment_state"][-1, 7:10]
    assert np.abs(obj[:2] - basket[:2]).max() < 0.061  # in the basket at the end
    stats, binary = compute_stats(ds)
    assert binary["action"] == [6]  # the gripper command is binary: the candidate raw dim
    assert stats["observation.state"]["min"][2] < stats["observation.state"]["max"][2]
    batch = collate([ChunkedDataset(ds, horizon=8)[i] for i in (0, len(ds) - 1)])
    assert batch["action"].shape == (2, 8, 7) and batch["action_is_pad"][1, 1:].all()
    meta = json.loads((out / "meta/generation.json").read_text())
    assert meta["total_frames"] == len(ds) and meta["time_s"] > 0


def test_libero_workers_bounded_by_cores_tasks_and_memory(monkeypatch):
    from vla_adapter.data import generate as gen_mod

    monkeypatch.setattr(gen_mod.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert gen_mod._libero_workers(10, 2, 64) == 2
    assert gen_mod._libero_workers(1, 2, 64) == 1  # one task: no worker process at all
    assert gen_mod._libero_workers(10, 50, 256) == 1  # finished tasks wait in memory: stay under ~2 GB


@pytest.mark.slow
def test_libero_env_reused_across_episodes_matches_a_fresh_one():
    """The env is built with hard_reset=False and reused: an episode must not depend on the one before it."""
    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.envs.libero_expert import LiberoObjectExpert

    def run(env, init_index, steps=25):
        expert = LiberoObjectExpert()
        env.reset(init_index)
        expert.reset(env)
        for _ in range(steps):
            env.step(expert.act(env))
        return env.env.get_sim_state()

    env = LiberoEnv("libero_object", 3, resolution=None)
    try:
        first = run(env, 0)
        run(env, 1)
        again = run(env, 0)
    finally:
        env.close()
    # the sim itself repeats to ~1e-13 (also with LIBERO's hard resets); no leak from the previous episode
    np.testing.assert_allclose(again, first, atol=1e-8)


def test_a_libero_rollout_does_not_depend_on_the_global_random_state():
    """robosuite's reset() places the objects with the unseeded global np.random before set_init_state replaces
    them; what the solver kept from that placement must not reach the rollout (it did, ~1e-6 from step ~30, and
    made every generated demonstration differ from process to process)."""
    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.envs.libero_expert import LiberoObjectExpert

    env = LiberoEnv("libero_object", 0, resolution=None)
    try:
        actions = []
        for seed in (0, 1):
            np.random.seed(seed)
            expert = LiberoObjectExpert()
            env.reset(0)
            expert.reset(env)
            run = []
            for _ in range(60):
                run.append(expert.act(env))
                env.step(run[-1], render=False)
            actions.append(np.array(run))
    finally:
        env.close()
    np.testing.assert_array_equal(actions[1], actions[0])


@pytest.mark.slow
def test_only_the_cameras_asked_for_are_rendered_and_stored(tmp_path):
    from vla_adapter.envs.libero import LiberoEnv

    with pytest.raises(ValueError, match="LIBERO cameras must be"):
        LiberoEnv("libero_object", 0, 32, cameras=["observation.images.top"])
    out = tmp_path / "one_cam"
    gen = generate("libero_object", 1, out, tasks=[6], resolution=32, fast_render=True, progress=False,
                   cameras=["observation.images.image"])  # fmt: skip
    assert gen["args"]["cameras"] == ["observation.images.image"] and gen["tasks"]["6"]["successes"] == 1
    ds = LeRobotDataset(out)
    frame = ds[0]
    assert frame["observation.images.image"].shape == (32, 32, 3)
    assert "observation.images.wrist_image" not in frame and "observation.images.wrist_image" not in ds.info["features"]
    with pytest.raises(ValueError, match="was generated with"):  # another camera set is another dataset
        generate("libero_object", 1, out, tasks=[6], resolution=32, fast_render=True, progress=False)


@pytest.mark.slow
def test_dart_noise_perturbs_the_executed_motion_and_records_the_experts_action():
    from vla_adapter.data.generate import rollout_libero
    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.envs.libero_expert import LiberoObjectExpert

    env, expert = LiberoEnv("libero_object", 0, None), LiberoObjectExpert()  # the soup can (flat boxes are harder)
    try:
        clean, ok_clean, _ = rollout_libero(env, expert, 0)
        executed, step = [], env.step
        env.step = lambda a, render=True: executed.append(np.array(a)) or step(a, render)  # what the sim gets
        noisy, ok_noisy, _ = rollout_libero(env, expert, 0, noise=0.1, noise_seed=3)
        env.step = step
        again, _, _ = rollout_libero(env, expert, 0, noise=0.1, noise_seed=3)
    finally:
        env.close()
    assert ok_clean and ok_noisy  # the expert corrects the perturbations and still succeeds
    # the noise is a function of its seed (the sim itself repeats to ~1e-5 across soft resets)
    np.testing.assert_allclose(noisy["action"], again["action"], atol=1e-3)
    n = min(len(clean["action"]), len(noisy["action"]))
    assert not np.allclose(clean["observation.state"][:n], noisy["observation.state"][:n])  # another path ...
    # ... the sim executed the recorded (expert's) action plus noise on the motion dims, the gripper untouched
    executed = np.stack(executed)  # (T, 7)
    diff = executed - noisy["action"]
    assert 0.05 < diff[:, :6].std() < 0.13 and np.abs(diff[:, :6]).max() > 0.2
    np.testing.assert_array_equal(diff[:, 6], 0.0)
    assert np.abs(executed).max() <= 1.0


@pytest.mark.slow
def test_replaying_a_stored_demonstration_through_the_evaluator_succeeds(tmp_path):
    """The evaluator's loop (init state, settling, action execution every step, the benchmark's success check)
    is the data's: a 'policy' that replays a stored episode's actions from its init state succeeds."""
    from types import SimpleNamespace

    import torch

    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.evaluate import run_episode

    out = tmp_path / "replay"
    generate("libero_object", 1, out, tasks=[2], resolution=32, fast_render=True, progress=False,
             cameras=["observation.images.image"])  # fmt: skip
    ds = LeRobotDataset(out)
    actions, init = torch.from_numpy(np.asarray(ds.action)), ds.episodes[0]["init_state_index"]

    class Replay:
        config = SimpleNamespace(n_action_steps=8, image_keys=["observation.images.image"])

        def reset(self):
            self.t = 0

        def select_action(self, batch, num_steps=None, **_):  # generator, timing: nothing to draw or time
            self.t += 1
            return actions[min(self.t - 1, len(actions) - 1)][None]  # (1, 7)

    env = LiberoEnv("libero_object", 2, 32, fast_render=True, cameras=["observation.images.image"])
    try:
        rec = run_episode(Replay(), env, init, 1, env.max_steps, append_object_state=False)
    finally:
        env.close()
    assert rec["success"] and rec["env_steps"] <= len(actions)
