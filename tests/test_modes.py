"""The sampled-chunk paths of a detour task: one observation, several noises, the commanded hand path."""

import numpy as np
import pytest
import torch

from tests.train_tiny import make_policy
from vla_adapter.envs.metaworld import MetaWorldEnv
from vla_adapter.modes import ACTION_SCALE, chunk_paths, plot_modes

pytestmark = pytest.mark.usefixtures("one_thread")


def test_paths_follow_each_sampled_chunk_from_the_hand(tmp_path):
    """Each path starts at the hand and moves by the chunk's own actions (checked against one chunk predicted
    here with the same noise); different noises give different chunks from a flow head."""
    policy = make_policy("flow_inn", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).eval()
    env = MetaWorldEnv("reach-around-v3", resolution=32, fast_render=True)
    paths = chunk_paths(policy, env, episode=25, num_steps=2, samples=4, seed=3)
    h = policy.config.horizon
    assert paths.shape == (4, h + 1, 2) and np.allclose(paths[:, 0], env.raw_obs[:2])
    from vla_adapter.evaluate import policy_observation

    noise = torch.randn(4, h, 4, generator=torch.Generator().manual_seed(3))[1:2]
    with torch.no_grad():
        chunk = policy.predict_action_chunk(policy_observation(env.observation(), env, policy.config.image_keys,
                                                               False), num_steps=2, noise=noise)  # fmt: skip
    want = env.raw_obs[:2] + np.cumsum(chunk[0, :, :2].clamp(-1, 1).numpy() * ACTION_SCALE, axis=0)
    assert np.allclose(paths[1, 1:], want, atol=1e-6)
    assert not np.allclose(paths[0], paths[1])
    png = plot_modes({"flow_inn@2": paths, "again": paths}, env, tmp_path / "modes.png")
    env.close()
    assert png.read_bytes()[:4] == b"\x89PNG"
