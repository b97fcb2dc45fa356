"""Meta-World demonstrations from the benchmark's experts, read back through the reader; resumable."""

import json

import numpy as np
import pytest

from vla_adapter.data import ChunkedDataset, LeRobotDataset, collate, compute_stats, load_stats
from vla_adapter.data.generate import generate
from vla_adapter.envs.metaworld import FPS, MetaWorldEnv, instruction


def test_metaworld_generate_read_back_and_resume(tmp_path):
    out = tmp_path / "mw"
    gen = generate(
        "metaworld:push-v3,reach-v3", 1, out, resolution=32, seed=0, noise=0.05, fast_render=True, progress=False
    )
    assert gen["tasks"]["push-v3"]["kept_episodes"] == 1 and gen["tasks"]["reach-v3"]["kept_episodes"] == 1
    ds = LeRobotDataset(out)
    assert ds.fps == 80 and ds.num_episodes == 2 and ds.version == "v2.1"
    frame = ds[0]
    assert frame["observation.images.image"].shape == (32, 32, 3)
    assert frame["observation.state"].shape == (39,) and frame["action"].shape == (4,)
    assert frame["task"] == instruction("push-v3") == "push the puck to the goal"
    assert ds[len(ds) - 1]["task"] == "reach to the goal position"
    assert all(ep["success"] for ep in ds.episodes.values())
    # DART-style: the expert's own action is recorded (unclipped), not the noisy one that was executed
    env = MetaWorldEnv("push-v3", seed=0)
    env.reset(0)
    assert np.allclose(ds.action[0], env.expert_action())
    assert env.fps == FPS == ds.fps  # the dataset's rate is the env's
    env.close()
    meta = json.loads((out / "meta/generation.json").read_text())
    rec = meta["tasks"]["push-v3"]
    assert rec["success_rate"] == rec["successes"] / rec["attempts"] > 0 and rec["kept_frames"] == len(
        [i for i in range(len(ds)) if ds.episode_index[i] == 0]
    )
    stats, _ = compute_stats(ds)
    assert load_stats(out) == json.loads(json.dumps(stats))  # written by generate, next to the data
    assert len(stats["observation.state"]["mean"]) == 39 and len(stats["action"]["q99"]) == 4
    batch = collate([ChunkedDataset(ds, horizon=5)[i] for i in (0, len(ds) - 1)])
    assert batch["action"].shape == (2, 5, 4) and batch["action_is_pad"][1].tolist() == [False] + [True] * 4

    # an interrupted run leaves unlisted files behind: a rerun removes them and continues where it stopped
    orphan = out / "data/chunk-000/episode_000002.parquet"
    orphan.write_bytes(b"half-written")
    (out / "data/chunk-000/episode_000003.parquet.tmp").write_bytes(b"x")
    first = {e: ds.episodes[e]["noise_seed"] for e in ds.episodes}
    gen = generate(
        "metaworld:push-v3,reach-v3",
        2,
        out,
        tasks=[0],
        resolution=32,
        seed=0,
        noise=0.05,
        fast_render=True,
        progress=False,
    )
    assert not (out / "data/chunk-000/episode_000003.parquet.tmp").exists()
    ds = LeRobotDataset(out)
    assert ds.num_episodes == 3 and gen["tasks"]["push-v3"]["kept_episodes"] == 2
    assert {e: ds.episodes[e]["noise_seed"] for e in (0, 1)} == first  # earlier episodes untouched
    assert ds.episodes[2]["task_id"] == "push-v3" and ds.episodes[2]["attempt"] >= 1
    with pytest.raises(ValueError, match="was generated with"):
        generate("metaworld:push-v3,reach-v3", 2, out, resolution=64, progress=False)
    before = (out / "meta/episodes.jsonl").read_text()
    with pytest.raises(ValueError, match=r"was generated with fast_render True \(now False\)"):  # other pixels
        generate("metaworld:push-v3,reach-v3", 3, out, resolution=32, noise=0.05, fast_render=False, progress=False)
    assert (out / "meta/episodes.jsonl").read_text() == before  # nothing mixed in


def test_metaworld_without_camera(tmp_path):
    generate("metaworld:reach-v3", 1, tmp_path / "mw", resolution=0, fast_render=True, progress=False)
    ds = LeRobotDataset(tmp_path / "mw")
    assert ds.map.cameras == {} and ds[0]["observation.state"].shape == (39,)


def _straight_to_goal(obs: np.ndarray) -> np.ndarray:
    """The average of the two detours: straight at the goal."""
    move = 10.0 * (obs[-3:] - obs[:3])
    return np.array([*(move / max(1.0, np.abs(move).max())), 0.0], dtype=np.float32)


def test_reach_around_needs_a_side_and_its_expert_takes_either():
    """Both sides' expert succeeds; going straight (what averaging the sides gives) enters the column and fails
    the episode even though it reaches the goal."""
    env = MetaWorldEnv("reach-around-v3")
    for ep in range(3):
        for mode in ("left", "right"):
            env.reset(ep, mode)
            done = False
            while not done and env.elapsed_steps < env.max_steps:
                _, _, done, _ = env.step(env.expert_action(), render=False)
            assert done and not env.failed and env.passed_side == env.mode == mode
        env.reset(ep)
        for _ in range(80):
            _, _, done, info = env.step(_straight_to_goal(env.raw_obs), render=False)
            assert not done
        assert env.failed and info["success"]  # at the goal, but through the column
    assert env.reset(0) is not None and env.mode == "left"  # the default side
    with pytest.raises(ValueError, match="mode must be one of"):
        env.reset(0, "up")


def test_the_one_rollout_stops_at_success_at_failure_at_the_limit_and_when_the_actor_is_done():
    """envs.rollout, the loop of the generators, the evaluator and replay, on the real detour task: the expert
    stops at its first success, going straight stops when the column is entered, max_steps and act() -> None
    stop it too; on_step sees the chosen action, the env gets the perturbed one."""
    from vla_adapter.envs import rollout

    env = MetaWorldEnv("reach-around-v3")
    success, full = rollout(env, lambda obs, i: env.expert_action(), 0, env.max_steps, mode="right")
    assert success and env.elapsed_steps == full < env.max_steps and not env.failed and env.passed_side == "right"
    seen, executed, step = [], [], env.step
    env.step = lambda a, render=True: executed.append(np.array(a)) or step(a, render)
    success, steps = rollout(env, lambda obs, i: env.expert_action(), 0, env.max_steps, mode="right",
                             on_step=lambda obs, a: seen.append(a), perturb=lambda a: 0.5 * a)  # fmt: skip
    env.step = step
    assert success and full < steps == len(seen) == len(executed)  # at half speed, later
    np.testing.assert_allclose(np.stack(executed), 0.5 * np.stack(seen))
    success, steps = rollout(env, lambda obs, i: _straight_to_goal(env.raw_obs), 0, env.max_steps)
    assert not success and env.failed and steps == env.elapsed_steps < 80  # stopped in the column
    assert rollout(env, lambda obs, i: env.expert_action(), 0, 5) == (False, 5)
    assert rollout(env, lambda obs, i: None if i == 3 else env.expert_action(), 0, 50) == (False, 3)
    assert env.environment_state().shape == (0,)
    env.close()


def test_multimodal_generation_records_each_episodes_side(tmp_path):
    gen = generate("metaworld:reach-around-v3", 6, tmp_path / "mm", resolution=0, progress=False, multimodal=True)
    eps = [json.loads(line) for line in (tmp_path / "mm" / "meta" / "episodes.jsonl").read_text().splitlines()]
    modes = [e["mode"] for e in eps]
    # every start shown both ways: positions 0, 0, 1, 1, 2, 2, left then right
    assert modes == ["left", "right"] * 3 and [e["variation"] for e in eps] == [0, 0, 1, 1, 2, 2]
    assert gen["args"]["multimodal"] == "paired"
    ds = LeRobotDataset(tmp_path / "mm")
    firsts = [ds.state[ds.episode_bounds[e][0]] for e in sorted(ds.episode_bounds)]
    for a, b in zip(firsts[::2], firsts[1::2], strict=True):
        np.testing.assert_array_equal(a, b)  # the pair starts from one observation
    assert np.abs(firsts[0] - firsts[2]).max() > 0.01
    assert gen["tasks"]["reach-around-v3"]["kept_modes"] == {m: modes.count(m) for m in set(modes)}
    with pytest.raises(ValueError, match="--multimodal: no task of metaworld:reach-v3 has two strategies"):
        generate("metaworld:reach-v3", 1, tmp_path / "no", resolution=0, progress=False, multimodal=True)
    assert not (tmp_path / "no").exists()
