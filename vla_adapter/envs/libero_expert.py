"""A scripted expert for ``libero_object`` ("pick up the X and place it in the basket").

It reads privileged simulator state (object poses and collision geometry), so it exists only to make
demonstrations: settle, above the object, descend, close, lift until the object clears the basket rim,
carry over the basket, lower, open, retreat. The choices that matter (found on all ten tasks):
the grasp height by object kind (flat boxes at the floor, cans at their centre, bottles and cartons
4.5 cm below their top) and the hand's yaw and offset along the object, chosen so that the hand
(about +-10.5 cm along the finger axis) does not land on a neighbouring object.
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
CLOSE_STEPS, OPEN_STEPS, RETREAT_STEPS = 15, 12, 8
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
        inner = env.env.env
        self.target = inner.obj_of_interest[0]
        self.basket = next(n for n in inner.obj_of_interest[1:] if "basket" in n)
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
        self.grasp_z = grasp_z
        self.grasp_offset_z = grasp_z - pos[2]
        r0 = Rotation.from_quat(env.raw_obs["robot0_eef_quat"])  # xyzw; the hand points down at reset
        self.base_rot = r0
        self.phase, self.count, self.done = "above", 0, False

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
        o = env.raw_obs
        obj = o[f"{self.target}_pos"]
        eef = o["robot0_eef_pos"]
        basket = o[f"{self.basket}_pos"]
        self.count += 1
        if self.phase == "above":
            a, e = self._move(env, np.array([*self.grasp_xy, self.grasp_z + 0.10]), -1.0)
            rot_ok = (self._target_rot() * Rotation.from_quat(o["robot0_eef_quat"]).inv()).magnitude() < 0.05
            if e < 0.01 and rot_ok:
                self.phase, self.count = "descend", 0
        elif self.phase == "descend":
            a, e = self._move(env, np.array([*self.grasp_xy, self.grasp_z]), -1.0)
            if e < 0.006 or self.count > 40:
                self.phase, self.count = "close", 0
        elif self.phase == "close":
            a, _ = self._move(env, np.array([*self.grasp_xy, self.grasp_z]), 1.0)
            if self.count >= CLOSE_STEPS:
                self.phase, self.count = "lift", 0
                self.hold = eef - obj  # hand relative to the object, once grasped
        elif self.phase == "lift":
            lift_z = eef[2] + (BASKET_RIM_Z + RIM_CLEARANCE - (obj[2] - self.bottom_offset)) + 0.01
            a, _ = self._move(env, np.array([eef[0], eef[1], lift_z]), 1.0)
            if obj[2] - self.bottom_offset > BASKET_RIM_Z + RIM_CLEARANCE:
                self.phase, self.count = "carry", 0
                self.carry_z = eef[2]
        elif self.phase == "carry":
            goal = np.array([basket[0] + self.hold[0], basket[1] + self.hold[1], self.carry_z])
            a, e = self._move(env, goal, 1.0)
            if np.linalg.norm((obj - basket)[:2]) < 0.015:
                self.phase, self.count = "lower", 0
        elif self.phase == "lower":
            goal = np.array([basket[0] + self.hold[0], basket[1] + self.hold[1], 0.06 + self.bottom_offset])
            goal[2] += self.hold[2]
            a, e = self._move(env, goal, 1.0)
            if obj[2] - self.bottom_offset < 0.07 or self.count > 40:
                self.phase, self.count = "open", 0
        elif self.phase == "open":
            a, _ = self._move(env, eef.copy(), -1.0)
            a[:3] = 0.0
            if self.count >= OPEN_STEPS:
                self.phase, self.count = "retreat", 0
        else:  # retreat
            a, _ = self._move(env, np.array([eef[0], eef[1], eef[2] + 0.05]), -1.0)
            if self.count >= RETREAT_STEPS:
                self.done = True
        return a
