"""A privileged, scripted pick-and-place policy for smoke-testing the LIBERO evaluation loop.

Target task: libero_object, task 6, "pick up the butter and place it in the basket".
The butter is a flat box (about 7.6 x 4 x 1.7 cm) lying near the robot; its short side fits the Panda
gripper, and dropping it anywhere over the basket satisfies the goal (In butter_1 basket_1_contain_region).
The script reads the goal from the task's BDDL (`In <object> <container>_contain_region`), so the other
libero_object tasks use the same code path, but only the butter task is tuned and checked.

It speaks the same interface as openpi's client (`infer(element) -> {"actions": [K, 7]}`), but reads the
simulator state directly (object and gripper poses) instead of the images, and returns one action per
call so that the loop re-plans every step.  Nothing in it is random: a fixed seed and initial state give
the same trajectory.

Actions are robosuite OSC_POSE deltas: each of the first three components in [-1, 1] asks for a goal
0.05 m away from the current gripper position per unit (rotation: 0.5 rad per unit); the last component
is the gripper, -1 open and +1 close.  With the controller's gains (kp 150, critically damped) a
saturated command moves the gripper about 1.5 cm per 20 Hz step.
"""

from __future__ import annotations

import numpy as np

POS_SCALE = 0.05  # metres per unit of action (controller output_max)
ROT_SCALE = 0.5  # radians per unit of action
OPEN, CLOSE = -1.0, 1.0


def _rotation_to_axis_angle(mat: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(mat) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([mat[2, 1] - mat[1, 2], mat[0, 2] - mat[2, 0], mat[1, 0] - mat[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle close to pi: take the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(mat) + 1.0) / 2.0, 0.0))
        norm = np.linalg.norm(axis)
    return axis / norm * angle


class ScriptedPickPlace:
    """State machine: above -> descend -> grasp -> lift -> carry -> release."""

    HOVER = 0.04  # pre-grasp height above the object's top (m)
    CARRY_Z = 0.20  # travel height while carrying (basket rim is at about 0.14 m)
    CLEAR_Z = 0.05  # lift straight up to this height before heading for the container

    def __init__(self, env):
        self.env = env
        self.reset()

    # -- simulator reads -------------------------------------------------------------------------
    def _sim(self):
        return self.env.env.sim

    def _goal(self):
        base = self.env.env
        for predicate in base.parsed_problem["goal_state"]:
            if predicate[0].lower() in ("in", "on") and len(predicate) == 3:
                container = predicate[2]
                if container.endswith("_contain_region"):  # a site on the container: use its body
                    container = container[: -len("_contain_region")]
                return predicate[1], container
        raise ValueError(f"no pick-and-place goal in {base.parsed_problem['goal_state']}")

    def _body_box(self, body_name: str):
        """World-frame bounding box of the collision geoms under one object's root body."""
        model, data = self._sim().model._model, self._sim().data._data
        root = self.env.env.obj_body_id[body_name]
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for geom in range(model.ngeom):
            if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
                continue  # visual-only geom
            body = model.geom_bodyid[geom]
            while body > 0 and body != root:
                body = model.body_parentid[body]
            if body != root:
                continue
            rot = data.geom_xmat[geom].reshape(3, 3)
            centre = data.geom_xpos[geom] + rot @ model.geom_aabb[geom][:3]
            half = np.abs(rot) @ model.geom_aabb[geom][3:]
            lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
        return lo, hi

    def _gripper(self):
        robot = self.env.env.robots[0]
        data = self._sim().data
        pos = np.array(data.site_xpos[robot.eef_site_id])
        rot = np.array(data.site_xmat[robot.eef_site_id]).reshape(3, 3)
        fingers = np.array([data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes])
        return pos, rot, fingers

    # -- policy interface ------------------------------------------------------------------------
    def reset(self) -> None:
        self.phase = "above"
        self.phase_steps = 0
        self.hold_rot = None
        self.last_fingers = None
        self.grasp_z = None

    def get_server_metadata(self) -> dict:
        return {"policy": "scripted_pick_place"}

    def _move(self, pos, rot, target, gripper, gain=1.0):
        action = np.zeros(7)
        action[:3] = np.clip(gain * (np.asarray(target) - pos) / POS_SCALE, -1.0, 1.0)
        action[3:6] = np.clip(_rotation_to_axis_angle(self.hold_rot @ rot.T) / ROT_SCALE, -1.0, 1.0)
        action[6] = gripper
        return action

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def infer(self, element: dict) -> dict:
        del element  # privileged policy: everything comes from the simulator
        pos, rot, fingers = self._gripper()
        if self.hold_rot is None:
            self.hold_rot = rot.copy()  # keep the initial, top-down orientation throughout
        obj, container = self._goal()
        lo, hi = self._body_box(obj)
        centre = (lo + hi) / 2.0
        self.phase_steps += 1

        if self.phase == "above":
            target = np.array([centre[0], centre[1], hi[2] + self.HOVER])
            action = self._move(pos, rot, target, OPEN, gain=1.5)
            if np.linalg.norm(target - pos) < 0.015 or self.phase_steps > 60:
                self._next("descend")
        elif self.phase == "descend":
            # fingertips at the object's mid-height, but never lower than 1 cm above the floor/table
            self.grasp_z = max(centre[2], lo[2] + 0.01)
            target = np.array([centre[0], centre[1], self.grasp_z])
            action = self._move(pos, rot, target, OPEN, gain=1.5)
            if abs(pos[2] - self.grasp_z) < 0.008 or self.phase_steps > 40:
                self._next("grasp")
        elif self.phase == "grasp":
            action = self._move(pos, rot, pos, CLOSE)
            settled = self.last_fingers is not None and np.abs(fingers - self.last_fingers).max() < 1e-4
            if (settled and self.phase_steps > 3) or self.phase_steps > 12:
                self._next("lift")
        elif self.phase == "lift":
            target = np.array([pos[0], pos[1], self.CARRY_Z])
            action = self._move(pos, rot, target, CLOSE)
            if pos[2] > self.grasp_z + self.CLEAR_Z or self.phase_steps > 40:
                self._next("carry")
        elif self.phase == "carry":
            c_lo, c_hi = self._body_box(container)
            target = np.array([(c_lo[0] + c_hi[0]) / 2.0, (c_lo[1] + c_hi[1]) / 2.0, self.CARRY_Z])
            action = self._move(pos, rot, target, CLOSE, gain=1.5)
            high_enough = pos[2] > c_hi[2] + 0.03
            if (high_enough and np.linalg.norm(target[:2] - pos[:2]) < 0.03) or self.phase_steps > 80:
                self._next("release")
        else:  # release, then hold still while the object drops in
            action = self._move(pos, rot, pos, OPEN)
        self.last_fingers = fingers
        return {"actions": action[None, :].astype(np.float32)}
