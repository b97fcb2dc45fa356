"""A scripted expert for ``libero_object`` ("pick up the X and place it in the basket").

It reads privileged simulator state (object poses and collision geometry), so it exists only to make
demonstrations: settle, above the object, descend, close, lift until the object clears the basket rim,
carry over the basket, lower, open, retreat. The choices that matter (found on all ten tasks):
the grasp height by object kind (flat boxes at the floor, cans at their centre, bottles and cartons
4.5 cm below their top) and the hand's yaw and offset along the object, chosen so that the hand
(about +-10.5 cm along the finger axis) does not land on a neighbouring object.

The phase (approach, descend, close, lift, carry, lower, open, retreat) is recomputed at every step from
what a policy observes: the hand's pose, the finger opening, the object's and the basket's poses. There
are no step counters and no quantities remembered from an earlier phase (the grasp plan is fixed per
episode from the initial scene, relative to the object). An earlier version counted steps (close 15,
open 12, a 40-step descent timeout the hand hit on every bottle); its demonstrations gave the same
observation different actions, and a state-only regression fitted to them failed the bottles and cartons.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vla_adapter.envs.libero import LiberoEnv

BASKET_RIM_Z = 0.141  # top of the basket's walls (collision geometry, world z)
RIM_CLEARANCE = 0.03  # lift until the object's bottom is this far above the rim
HAND_HALF_LENGTH = 0.105  # the Panda hand spans +-10.5 cm along the finger (closing) axis
HAND_HALF_WIDTH = 0.035
MAX_GRASP_WIDTH = 0.065  # the fingers open to 8 cm
APPROACH_HEIGHT = 0.10  # the hand turns and aligns this far above the grasp point, then descends
GRIP_OPEN, GRIP_EMPTY = 0.075, 0.005  # finger opening (m): above = open, below = closed on nothing
FINGER_STOP = 0.0005  # the fingers have stopped closing when the opening changes less than this in a step
OVER_BASKET = 0.02  # lower once the object is this close (xy) to the basket centre
CARRY_BOTTOM_Z = BASKET_RIM_Z + RIM_CLEARANCE + 0.01  # the object's bottom while carrying
LOWER_BOTTOM_Z = 0.06  # lower the object's bottom towards this height (the check fires on the way)
RETREAT_HEIGHT = 0.12  # done once the open hand is this far above the object's origin
POS_GAIN, ROT_GAIN = 30.0, 4.0  # action per metre / per radian of error (a = 1 moves ~1.25 cm per step)


def object_extent(env: LiberoEnv, name: str) -> np.ndarray:
    """World-frame corners (N, 3) of the collision geoms of object ``name``."""
    sim = env.env.env.sim
    m, d = sim.model._model, sim.data._data
    root = sim.model.body_name2id(env.env.env.objects_dict[name].root_body)

    def under_root(body: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = m.body_parentid[body]
        return False

    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])  # (8, 3)
    corners = []
    for g in range(m.ngeom):
        if (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0) or not under_root(m.geom_bodyid[g]):
            continue
        c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        local = c + signs * h  # (8, 3) in the geom frame
        corners.append(d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(corners)


def _rect_distance(p: np.ndarray, centre: np.ndarray, u: np.ndarray, v: np.ndarray) -> float:
    """Distance from point p (2,) to the hand's footprint rectangle (long axis u, short axis v)."""
    rel = p - centre
    du = max(abs(rel @ u) - HAND_HALF_LENGTH, 0.0)
    dv = max(abs(rel @ v) - HAND_HALF_WIDTH, 0.0)
    return float(np.hypot(du, dv))


class LiberoObjectExpert:
    """``expert.reset(env)`` after ``env.reset``; then ``expert.act(env) -> (7,)`` every step; ``done``."""

    def reset(self, env: LiberoEnv) -> None:
        self.target, self.basket = env.target_and_basket()
        pts = object_extent(env, self.target)
        bottom, top = pts[:, 2].min(), pts[:, 2].max()
        height = top - bottom
        if height < 0.03:  # flat boxes (butter, cream cheese, pudding): at the floor
            grasp_z = bottom + 0.008
        elif height < 0.09:  # cans: at their centre
            grasp_z = (bottom + top) / 2
        else:  # bottles and cartons: below the top
            grasp_z = top - 0.045
        pos = env.raw_obs[f"{self.target}_pos"]
        self.bottom_offset = pos[2] - bottom  # object origin above its bottom
        self.grasp_xy, self.yaw = self._choose_grasp(env, pts, grasp_z)
        self.grasp_rel = np.array([*self.grasp_xy, grasp_z]) - pos  # the grasp point relative to the object
        # the fingers touch bottle shoulders and can rims ~1 cm above the grasp point (the hand stalls): close
        # from there; flat boxes need the fingers at the floor
        self.grasp_tol_z = 0.015 if height >= 0.03 else 0.006
        r0 = Rotation.from_quat(env.raw_obs["robot0_eef_quat"])  # xyzw; the hand points down at reset
        self.base_rot = r0
        self.phase, self.done, self.prev_width = "above", False, None

    def _choose_grasp(self, env: LiberoEnv, pts: np.ndarray, grasp_z: float) -> tuple[np.ndarray, float]:
        """The (xy, yaw) with the most clearance to the neighbours that reach the hand's height."""
        xy = pts[:, :2]
        centre = (xy.min(0) + xy.max(0)) / 2
        others = []
        for name in env.object_names():
            if name == self.target:
                continue
            q = object_extent(env, name)
            if q[:, 2].max() > grasp_z + 0.02:  # short neighbours pass under the hand
                others.append(q[:, :2])
        best, best_score = (centre, 0.0), -np.inf
        for yaw_deg in range(-90, 91, 15):
            yaw = np.deg2rad(yaw_deg)
            u = np.array([-np.sin(yaw), np.cos(yaw)])  # finger axis: world y at yaw 0
            v = np.array([np.cos(yaw), np.sin(yaw)])
            width = np.ptp(xy @ u)
            if width > MAX_GRASP_WIDTH:
                continue
            half_len = np.ptp(xy @ v) / 2
            for off in (-0.02, -0.01, 0.0, 0.01, 0.02):
                if abs(off) > max(half_len - 0.015, 0.0):
                    continue
                c = centre + off * v
                clearance = min((min(_rect_distance(p, c, u, v) for p in q) for q in others), default=1.0)
                score = min(clearance, 0.04) - 0.01 * abs(yaw) - 0.2 * abs(off)  # enough room, then small moves
                if score > best_score:
                    best, best_score = (c, yaw), score
        return best

    def _target_rot(self) -> Rotation:
        return Rotation.from_euler("z", self.yaw) * self.base_rot

    def _move(self, env: LiberoEnv, target: np.ndarray, gripper: float) -> tuple[np.ndarray, float]:
        o = env.raw_obs
        err = target - o["robot0_eef_pos"]
        rot_err = (self._target_rot() * Rotation.from_quat(o["robot0_eef_quat"]).inv()).as_rotvec()
        a = np.concatenate([np.clip(err * POS_GAIN, -1, 1), np.clip(rot_err * ROT_GAIN, -0.5, 0.5), [gripper]])
        return a, float(np.linalg.norm(err))

    def act(self, env: LiberoEnv) -> np.ndarray:
        """The action for the current observation. The phase is a function of what the policy observes (hand
        pose, finger opening, object and basket poses; the grasp plan is fixed per episode from the initial
        scene), so a memoryless policy can imitate it: no step counters, no remembered quantities."""
        o = env.raw_obs
        obj, eef, basket = o[f"{self.target}_pos"], o["robot0_eef_pos"], o[f"{self.basket}_pos"]
        q = o["robot0_gripper_qpos"]
        width = float(q[0] - q[1])  # finger opening: ~0.08 open, the object's width when closed on it
        # expert-only memory: whether the fingers stopped closing (the policy reads it from the width)
        stopped = self.prev_width is not None and abs(width - self.prev_width) < FINGER_STOP
        self.prev_width = width
        bottom = obj[2] - self.bottom_offset  # the object's lowest point, world z
        grasp = obj + self.grasp_rel  # the grasp point moves with the object
        held = GRIP_EMPTY < width < GRIP_OPEN and np.linalg.norm((eef - obj)[:2]) < 0.04 and eef[2] - obj[2] < 0.12
        rot_ok = (self._target_rot() * Rotation.from_quat(o["robot0_eef_quat"]).inv()).magnitude() < 0.05
        at_grasp = np.linalg.norm((grasp - eef)[:2]) < 0.008 and abs(grasp[2] - eef[2]) < self.grasp_tol_z and rot_ok
        if env.env.env._check_success():  # inside the basket: open, then retreat upwards
            if held:
                self.phase = "open"
                a, _ = self._move(env, eef.copy(), -1.0)
                a[:3] = 0.0
            else:
                self.phase = "retreat"
                a, _ = self._move(env, np.array([eef[0], eef[1], eef[2] + 0.05]), -1.0)
                if width < GRIP_OPEN:
                    a[:3] = 0.0  # still opening
                self.done = width >= GRIP_OPEN and eef[2] - obj[2] > RETREAT_HEIGHT
        elif held and (stopped or not at_grasp):  # carry: lift over the rim, across, down into the basket
            hold = eef - obj  # hand relative to the object
            over = np.linalg.norm((obj - basket)[:2]) < OVER_BASKET
            if over:
                self.phase = "lower"
                goal = np.array([basket[0] + hold[0], basket[1] + hold[1], eef[2] + (LOWER_BOTTOM_Z - bottom)])
            elif bottom < BASKET_RIM_Z + RIM_CLEARANCE:
                self.phase = "lift"
                goal = np.array([eef[0], eef[1], eef[2] + (BASKET_RIM_Z + RIM_CLEARANCE + 0.01 - bottom)])
            else:
                self.phase = "carry"
                goal = np.array([basket[0] + hold[0], basket[1] + hold[1], eef[2] + (CARRY_BOTTOM_Z - bottom)])
            a, _ = self._move(env, goal, 1.0)
        elif at_grasp:  # close on the object, holding the hand still
            self.phase = "close"
            a, _ = self._move(env, grasp, 1.0)
        else:  # approach, gripper open: above the grasp point, turned to the grasp yaw, then down
            xy_err = np.linalg.norm((grasp - eef)[:2])
            if xy_err < 0.01 and rot_ok:
                self.phase = "descend"
                a, _ = self._move(env, grasp, -1.0)
            else:
                self.phase = "above"
                a, _ = self._move(env, np.array([grasp[0], grasp[1], grasp[2] + APPROACH_HEIGHT]), -1.0)
        return a
