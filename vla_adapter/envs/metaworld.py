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


# Tasks of our own on a benchmark task's scene, where the number of inference steps matters: the straight path
# is forbidden, so an expert must choose a side and a head that averages the demonstrated sides fails.
# reach-around-v3: reach-v3 with a virtual column (not drawn) of PILLAR_RADIUS around the midpoint, in the
# horizontal plane, of the hand's start and the goal (reach-v3's start is fixed and the goal is in the state, so
# a policy can place the column); entering it
# fails the episode. Its expert passes the column on one side, through a via-point DETOUR from the straight
# line: always on the left, or (generate ``--multimodal``) each position twice, once on each side.
DETOUR_TASKS = {"reach-around-v3": "reach-v3"}
INSTRUCTIONS["reach-around-v3"] = "reach to the goal position around the pillar"
PILLAR_RADIUS, DETOUR = 0.03, 0.07  # m; the straight reaches are 0.2-0.32 m long in the horizontal plane
MODES = ("left", "right")


def instruction(task: str) -> str:
    return INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


def known_tasks() -> list[str]:
    rendering_defaults()  # before mujoco is imported
    from metaworld.policies import ENV_POLICY_MAP

    return sorted([*ENV_POLICY_MAP, *DETOUR_TASKS])


def paired_attempt(attempt: int) -> tuple[int, str]:
    """Multimodal demonstrations of a detour task: attempt k starts from position k // 2 and passes on side
    k % 2, so every position is shown both ways from the same first observation (with one side per position,
    a head can learn the side as a function of the position and never has to choose)."""
    return attempt // 2, MODES[attempt % 2]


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
    """One Meta-World MT1 task (an ``envs.Env``); ``reset(episode)`` sets one of the benchmark's goal/object
    positions."""

    def __init__(self, task: str, seed: int = 0, resolution: int | None = None, fast_render: bool = False):
        """``fast_render``: no MSAA and no shadows (about 3x faster on software GL; pixels differ slightly)."""
        check_tasks([task])
        import metaworld
        from metaworld.policies import ENV_POLICY_MAP

        self.task, self.resolution, self.seed = task, resolution, seed
        scene = DETOUR_TASKS.get(task, task)
        # The MT1 benchmark's 50 goal/object positions, chosen explicitly per episode (reset(episode)):
        # gymnasium's Meta-World/MT1 samples one *before* seeding, so its episodes cannot be reproduced.
        benchmark = metaworld.MT1(scene, seed=seed)
        self.variations = list(benchmark.train_tasks)
        kwargs = {"render_mode": "rgb_array", "camera_name": CAMERA, "width": resolution, "height": resolution}
        self.env = benchmark.train_classes[scene](**(kwargs if resolution else {}))
        if fast_render:  # read when the renderer's context is made, at the first render
            model = self.env.model
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
        self.expert = None if task in DETOUR_TASKS else ENV_POLICY_MAP[task]()
        self.max_steps = int(self.env.max_path_length)
        self.fps = round(1.0 / self.env.dt)
        self.raw_obs = None
        self.mode, self.failed = None, False  # detour tasks: this episode's side; the column was entered

    def reset(self, episode: int, mode: str = MODES[0]) -> dict:
        """Episode ``episode``: the benchmark's positions number ``episode`` mod 50, reproducibly; on a detour
        task the expert passes the column on side ``mode`` (the policy is not told: the side is its choice)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.env.set_task(self.variations[episode % len(self.variations)])
        self.raw_obs, _ = self.env.reset(seed=episode)
        if self.task in DETOUR_TASKS:
            hand, goal = self.raw_obs[:3], self.raw_obs[-3:]
            self.pillar = (hand[:2] + goal[:2]) / 2
            self.mode = mode
            line = (goal[:2] - hand[:2]) / np.linalg.norm(goal[:2] - hand[:2])
            self.line, self.left = line, np.array([-line[1], line[0]])  # the left: the line turned by +90 degrees
            side = self.left if self.mode == "left" else -self.left
            self.via = np.array([*(self.pillar + DETOUR * side), (hand[2] + goal[2]) / 2])
            self.passed_via, self.failed, self.passed_side = False, False, None
        return self.observation()

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, dict]:
        """``done`` is the benchmark's own ``info["success"]`` (on a detour task: and the column never entered;
        once it is, ``failed`` is set and the episode cannot succeed); ``render=False`` skips the camera."""
        self.raw_obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        success = bool(info.get("success", 0.0))
        if self.task in DETOUR_TASKS:
            offset = self.raw_obs[:2] - self.pillar
            self.failed = self.failed or bool(np.linalg.norm(offset) < PILLAR_RADIUS)
            if self.passed_side is None and offset @ self.line >= 0:  # level with the column: on which side?
                self.passed_side = MODES[0] if offset @ self.left >= 0 else MODES[1]
            success = success and not self.failed
        return self.observation(render), float(reward), success, info

    @property
    def elapsed_steps(self) -> int:
        """Steps since the last reset (the benchmark's path length)."""
        return int(self.env.curr_path_length)

    def expert_action(self) -> np.ndarray:
        if self.expert is not None:
            return np.asarray(self.expert.get_action(self.raw_obs), dtype=np.float32)
        hand = self.raw_obs[:3]  # a detour task: to the via-point, then to the goal, in straight lines
        self.passed_via = self.passed_via or bool(np.linalg.norm(hand[:2] - self.via[:2]) < 0.015)
        target = self.raw_obs[-3:] if self.passed_via else self.via
        move = 10.0 * (target - hand)
        move /= max(1.0, float(np.abs(move).max()))  # saturated, but along the straight line to the target
        return np.array([*move, 0.0], dtype=np.float32)

    def environment_state(self) -> np.ndarray:
        """(0,): the 39-d state already holds the objects' and the goal's positions."""
        return np.zeros(0, dtype=np.float32)

    def observation(self, render: bool = True) -> dict:
        obs = {"observation.state": np.asarray(self.raw_obs, dtype=np.float32), "task": instruction(self.task)}
        if self.resolution and render:
            obs[CAMERA_KEY] = flip(self.env.render())
        return obs

    def close(self) -> None:
        self.env.close()
