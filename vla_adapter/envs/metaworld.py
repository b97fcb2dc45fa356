"""Meta-World (metaworld 3.1), with the benchmark's own scripted experts (``metaworld.policies``).

``MetaWorldEnv(task, seed, resolution)`` emits the dataset's keys: ``observation.state`` (39,) (the
benchmark observation: hand, gripper, two objects, goal), ``task`` (an instruction) and, with a
resolution, ``observation.images.image`` uint8 (H, W, 3) from the ``corner`` camera.
"""

from __future__ import annotations

import numpy as np

from vla_adapter.envs import rendering_defaults

STATE_DIM, ACTION_DIM = 39, 4  # metaworld observation / action sizes (sawyer_xyz_env.py)
CAMERA = "corner"  # the camera most Meta-World image policies use
CAMERA_KEY = "observation.images.image"
FPS = 80  # the env's control rate, 1 / dt (dt = 0.0125 s); what MetaWorldEnv.fps reads from the env
# Instructions for the tasks we script; others get "<task words>" from the name (e.g. "drawer open").
INSTRUCTIONS = {
    "pick-place-v3": "pick up the puck and place it at the goal",
    "push-v3": "push the puck to the goal",
    "reach-v3": "reach to the goal position",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-v3": "press the button",
    "button-press-topdown-v3": "press the button from the top",
    "window-open-v3": "open the window",
    "window-close-v3": "close the window",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "plate-slide-v3": "slide the plate into the goal",
    "coffee-push-v3": "push the mug under the coffee machine",
}


def instruction(task: str) -> str:
    return INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


def known_tasks() -> list[str]:
    rendering_defaults()  # before mujoco is imported
    from metaworld.policies import ENV_POLICY_MAP

    return sorted(ENV_POLICY_MAP)


def check_tasks(tasks: list[str]) -> list[str]:
    known = known_tasks()
    bad = [t for t in tasks if t not in known]
    if bad:
        raise ValueError(f"unknown Meta-World task(s) {bad}; known: {', '.join(known)}")
    return tasks


def flip(img: np.ndarray) -> np.ndarray:
    """IMPORTANT: MuJoCo renders with the image origin at the bottom-left; the rows are flipped so that the
    stored image is upright, and it is stored and fed the same way everywhere."""
    return np.ascontiguousarray(img[::-1])


class MetaWorldEnv:
    """One Meta-World MT1 task; ``reset(episode)`` sets one of the benchmark's goal/object positions."""

    def __init__(self, task: str, seed: int = 0, resolution: int | None = None, fast_render: bool = False):
        """``fast_render``: no MSAA and no shadows (about 3x faster on software GL; pixels differ slightly)."""
        check_tasks([task])
        import metaworld
        from metaworld.policies import ENV_POLICY_MAP

        self.task, self.resolution = task, resolution
        # The MT1 benchmark's 50 goal/object positions, chosen explicitly per episode (reset(episode)):
        # gymnasium's Meta-World/MT1 samples one *before* seeding, so its episodes cannot be reproduced.
        benchmark = metaworld.MT1(task, seed=seed)
        self.variations = list(benchmark.train_tasks)
        kwargs = {"render_mode": "rgb_array", "camera_name": CAMERA, "width": resolution, "height": resolution}
        self.env = benchmark.train_classes[task](**(kwargs if resolution else {}))
        if fast_render:  # read when the renderer's context is made, at the first render
            model = self.env.model
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
        self.expert = ENV_POLICY_MAP[task]()
        self.max_steps = int(self.env.max_path_length)
        self.fps = round(1.0 / self.env.dt)
        self.raw_obs = None

    def reset(self, episode: int) -> dict:
        """Episode ``episode``: the benchmark's positions number ``episode`` mod 50, reproducibly."""
        self.env.set_task(self.variations[episode % len(self.variations)])
        self.raw_obs, _ = self.env.reset(seed=episode)
        return self.observation()

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, dict]:
        """``done`` is the benchmark's own ``info["success"]``; ``render=False`` skips the camera."""
        self.raw_obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        return self.observation(render), float(reward), bool(info.get("success", 0.0)), info

    @property
    def elapsed_steps(self) -> int:
        """Steps since the last reset (the benchmark's path length)."""
        return int(self.env.curr_path_length)

    def expert_action(self) -> np.ndarray:
        return np.asarray(self.expert.get_action(self.raw_obs), dtype=np.float32)

    def observation(self, render: bool = True) -> dict:
        obs = {"observation.state": np.asarray(self.raw_obs, dtype=np.float32), "task": instruction(self.task)}
        if self.resolution and render:
            obs[CAMERA_KEY] = flip(self.env.render())
        return obs

    def close(self) -> None:
        self.env.close()
