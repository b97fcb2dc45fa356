"""Where a policy's sampled chunks go from one observation of a detour task (``metaworld:reach-around-v3``).

The expert passes the column on the left or on the right; a head that keeps the two modes apart samples chunks
that turn to one side or the other (both, over noises, if both were demonstrated), one that averages them
heads straight for the column. ``chunk_paths`` samples ``samples`` chunks with different noises from the same
observation and returns their commanded hand paths in the horizontal plane; ``plot_modes`` draws them, one
panel per head@steps, with the column, the goal and the expert's two via-points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ACTION_SCALE = 0.01  # m of hand motion per unit of Meta-World action (SawyerXYZEnv.action_scale)


def chunk_paths(policy, env, episode: int, num_steps: int, samples: int = 16, seed: int = 0) -> np.ndarray:
    """(samples, H + 1, 2): the hand's start and its commanded positions after each action of each sampled
    chunk, in the horizontal plane (action, clipped as the env does, * ACTION_SCALE summed; the hand lags its
    command a little). Meta-World policies read the state as given (no appended object state)."""
    import torch

    from vla_adapter.evaluate import policy_observation

    cfg = policy.config
    obs = env.reset(episode)
    one = policy_observation(obs, env, cfg.image_keys, False)
    batch = {k: (v * samples if isinstance(v, list) else v.expand(samples, *v.shape[1:])) for k, v in one.items()}
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(samples, cfg.horizon, cfg.action_dim, generator=g)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch, num_steps=num_steps, noise=noise).float().numpy()
    start = np.asarray(env.raw_obs[:2], dtype=np.float64)
    steps = np.cumsum(np.clip(chunk[:, :, :2], -1.0, 1.0) * ACTION_SCALE, axis=1)  # the env clips to [-1, 1]
    return np.concatenate([np.broadcast_to(start, (samples, 1, 2)), start + steps], axis=1)


def plot_modes(panels: dict[str, np.ndarray], env, path: str | Path) -> Path:
    """One panel per name (e.g. 'flow_inn@1') of ``chunk_paths`` output, with the column, the goal and the
    expert's two via-points of ``env``'s current episode; written as a PNG."""
    from vla_adapter.envs import rendering_defaults
    from vla_adapter.envs.metaworld import DETOUR, PILLAR_RADIUS

    rendering_defaults()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    goal, start = env.raw_obs[-3:-1], None
    for ax, (name, paths) in zip(axes.flat, panels.items(), strict=False):
        start = paths[0, 0]
        ax.add_patch(plt.Circle(env.pillar, PILLAR_RADIUS, color="0.6", alpha=0.6))
        for side in (1, -1):
            via = env.pillar + side * DETOUR * env.left
            ax.plot(*zip(start, via, goal, strict=True), ls=":", color="0.4", lw=1)
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], color="tab:blue", alpha=0.5, lw=1)
        ax.plot(*start, "ko", ms=4)
        ax.plot(*goal, "r*", ms=9)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle("sampled chunks from one observation (blue), expert's two detours (dotted), column (grey)",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
