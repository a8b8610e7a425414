"""Scripted experts for the FrankaKitchen tasks: a resolved-rate (Jacobian) controller that drives the
end effector through per-task waypoints placed relative to the task's handle, knob or switch.

No public scripted expert exists for `FrankaKitchen-v1` (its demonstrations were teleoperated). Each task
is a short list of phases: a target position for the end effector (relative to a site of the model, so it
follows the placement), the gripper's command, and optionally a wrist-roll rate. The controller turns the
position error into joint velocities with damped least squares on MuJoCo's site Jacobian, holding the
gripper's start orientation; a phase ends when the end effector is within its tolerance, or after its step
budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTION_SCALE = 2.0  # gymnasium-robotics maps an action of 1 to 2 rad/s (act_rng)
GAIN = 1.0  # of the position error closed per step: more overshoots (the servos lag a step)
NULL_GAIN = 1.0


@dataclass(frozen=True)
class Phase:
    site: str
    offset: tuple[float, float, float]
    gripper: float = 1.0  # +1 opens, -1 closes
    tolerance: float = 0.02
    max_steps: int = 35
    roll: float = 0.0  # joint-7 velocity (rad/s) added during the phase
    speed: float = 1.5  # m/s at most
    # Swing the end effector about a joint of the kitchen (a door's hinge, the switch's pivot) until the joint
    # has turned by `turn` rad from where the phase started, leading it by `lead` rad: the hand follows the
    # arc the handle travels instead of a straight line that slides off it.
    joint: str | None = None
    turn: float = 0.0
    lead: float = 0.15
    turn_hand: bool = False
    follow: bool = True  # False: the hand stays where the phase started (a wrist roll turns the joint)
    settle: bool = False  # on success, finish the phase before holding (a knob let go short of it springs back)
    orient: float = 1.0  # how firmly the hand keeps its orientation (of the position error's pull)


ROLL = 1.5


def _knob(site: str, joint: str) -> list[Phase]:
    """Fingers open across the knob's upright bar, closed on it, then the hand turned about the knob's axis."""
    return [
        Phase(site, (0.0, -0.1, 0.0), tolerance=0.015),
        Phase(site, (0.0, -0.03, 0.0), tolerance=0.01, max_steps=12),
        Phase(site, (0.0, -0.03, 0.0), gripper=-1, max_steps=3, tolerance=0.0),
        Phase(site, (0.0, -0.03, 0.0), gripper=-1, joint=joint, turn=-0.85, follow=False, max_steps=15, orient=0.0,
              roll=ROLL, settle=True),
    ]


PHASES: dict[str, list[Phase]] = {
    "light switch": [  # from the switch's right, across the front of its lever, then swing it left
        Phase("light_site", (0.05, -0.12, 0.0), gripper=-1),
        Phase("light_site", (0.05, -0.05, 0.0), gripper=-1),
        Phase("light_site", (0.02, -0.05, 0.0), gripper=-1, max_steps=6),
        Phase("light_site", (0.0, 0.0, 0.0), gripper=-1, joint="light_switch", turn=-0.6, lead=0.4, max_steps=14),
    ],
    "slide cabinet": [  # beside the handle on its left, then push it right along the door's rail
        Phase("slide_site", (-0.07, -0.1, -0.06), gripper=-1, tolerance=0.05),
        Phase("slide_site", (-0.07, -0.03, -0.06), gripper=-1, tolerance=0.03),
        Phase("slide_site", (0.35, -0.03, -0.06), gripper=-1, tolerance=0.03, max_steps=20),
    ],
    "microwave": [  # fingers open around the door's handle, closed on it, then the door swung open on its hinge
        Phase("microhandle_site", (0.0, -0.12, 0.09), tolerance=0.03),
        Phase("microhandle_site", (0.0, 0.01, 0.09), tolerance=0.015, max_steps=10),
        Phase("microhandle_site", (0.0, 0.01, 0.09), gripper=-1, max_steps=3, tolerance=0.0),
        Phase("microhandle_site", (0.0, 0.0, 0.0), gripper=-1, joint="microwave", turn=-0.9, lead=0.25,
              max_steps=25, speed=0.35),
    ],
    "hinge cabinet": [  # as the microwave: grip the right-hand door's handle and swing the door out on its hinge
        Phase("hinge_site2", (0.0, -0.1, -0.06), tolerance=0.05, max_steps=30),
        Phase("hinge_site2", (0.0, 0.01, -0.06), tolerance=0.015, max_steps=10),
        Phase("hinge_site2", (0.0, 0.01, -0.06), gripper=-1, max_steps=3, tolerance=0.0),
        Phase("hinge_site2", (0.0, 0.0, 0.0), gripper=-1, joint="right_hinge_cabinet", turn=1.3, lead=0.2,
              max_steps=40, speed=0.6),
    ],
    "kettle": [  # the closed hand against the kettle's front, then the kettle slid back onto the top burner
        Phase("kettle_site", (0.0, -0.17, 0.0), gripper=-1, tolerance=0.03),
        Phase("kettle_site", (0.0, -0.17, -0.19), gripper=-1, tolerance=0.015, max_steps=15),
        Phase("kettle_site", (0.0, 0.2, -0.19), gripper=-1, tolerance=0.02, speed=0.3, max_steps=30),
    ],
    "bottom burner": _knob("knob2_site", "knob_Joint_2"),
    "top burner": _knob("knob4_site", "knob_Joint_4"),
}


# The hand's turn from its start pose, per task, as a rotation vector in the world's axes (x: tip the fingers
# up or down; y: roll about the direction the hand reaches in; z: swing left or right).
HAND_TURN: dict[str, tuple[float, float, float]] = {
    "bottom burner": (0.0, 0.0, -0.3), "top burner": (0.0, 0.0, -0.2), "kettle": (-0.6, 0.0, -0.3),
    "microwave": (0.0, 0.0, 0.15), "hinge cabinet": (0.3, 0.0, 0.0)}


def _solve(jac: np.ndarray, twist: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """Joint velocities for a twist: damped least squares, steady near singular poses."""
    return jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(len(jac)), twist)


class KitchenExpert:
    """The scripted expert of one kitchen task: call it with the env each step for the next action."""

    def __init__(self, task: str):
        if task not in PHASES:
            raise ValueError(f"no scripted expert for kitchen task {task!r}; experts: {', '.join(PHASES)}")
        self.phases = PHASES[task]
        self.turn = np.asarray(HAND_TURN.get(task, (0.0, 0.0, 0.0)), dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self.phase, self.steps_in_phase, self.orientation, self.target = 0, 0, None, None
        self.done = False
        self.integral = np.zeros(3)

    def _joint(self, env, name: str) -> tuple[float, np.ndarray, np.ndarray]:
        import mujoco

        model, data = env.env.model, env.env.data
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        return float(data.qpos[model.jnt_qposadr[j]]), data.xanchor[j].copy(), data.xaxis[j].copy()

    def _start(self, env, phase: Phase, hand: np.ndarray) -> None:
        if phase.joint is not None:
            self.start_angle = self._joint(env, phase.joint)[0]
        if phase.joint is None or not phase.follow:
            self.target = env.site(phase.site) + np.asarray(phase.offset)
        else:
            self.target = hand.copy()
            self.start_orientation = self.orientation.copy()

    def _target(self, env, phase: Phase) -> np.ndarray:
        if phase.joint is None or not phase.follow:
            return self.target
        import mujoco

        angle, anchor, axis = self._joint(env, phase.joint)
        sign = np.sign(phase.turn)
        wanted = self.start_angle + sign * min(abs(phase.turn), sign * (angle - self.start_angle) + phase.lead)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, axis, wanted - self.start_angle)
        out = np.zeros(3)
        mujoco.mju_rotVecQuat(out, self.target - anchor, quat)
        if phase.turn_hand:  # the hand turns with the door, so its grip on the handle keeps its pose
            turn = np.zeros(9)
            mujoco.mju_quat2Mat(turn, quat)
            self.orientation = turn.reshape(3, 3) @ self.start_orientation
        return anchor + out

    def _finished(self, env, phase: Phase, error: np.ndarray) -> bool:
        if self.steps_in_phase >= phase.max_steps:
            return True
        if phase.joint is None:
            return bool(np.linalg.norm(error) < phase.tolerance)
        angle, _, _ = self._joint(env, phase.joint)
        return bool(abs(angle - self.start_angle) >= abs(phase.turn))

    def __call__(self, env) -> np.ndarray:
        import mujoco

        model, data = env.env.model, env.env.data
        ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        if self.orientation is None:
            quat, turn = np.zeros(4), np.zeros(9)
            angle = float(np.linalg.norm(self.turn))
            mujoco.mju_axisAngle2Quat(quat, self.turn / max(angle, 1e-12), angle)
            mujoco.mju_quat2Mat(turn, quat)
            self.orientation = turn.reshape(3, 3) @ data.site_xmat[ee].reshape(3, 3)
        phase = self.phases[self.phase]
        last = self.phase == len(self.phases) - 1
        if env.success() and (self.done or (last and not phase.settle)):  # hold still: further would pass the goal
            action = np.zeros(9)
            action[:7] = data.qfrc_bias[:7] / model.actuator_gainprm[:7, 0] / env.robot.dt / ACTION_SCALE
            action[7:] = phase.gripper
            return np.clip(action, -1.0, 1.0)
        if self.target is None:  # fixed when the phase starts: the site moves once it is pushed
            self._start(env, phase, data.site_xpos[ee])
        error = self._target(env, phase) - data.site_xpos[ee]
        if self._finished(env, phase, error):
            done = self.phase + 1 == len(self.phases)
            self.done = done and env.success()
            if not self.done:  # a phase done, or the last one done without success: the task over from its first
                self.phase, self.steps_in_phase = (0 if done else self.phase + 1), 0
                phase = self.phases[self.phase]
                self._start(env, phase, data.site_xpos[ee])
                error = self._target(env, phase) - data.site_xpos[ee]
        self.steps_in_phase += 1
        dt = env.robot.dt
        velocity = GAIN * error / dt
        norm = np.linalg.norm(velocity)
        if norm > phase.speed:
            velocity *= phase.speed / norm
        current = data.site_xmat[ee].reshape(3, 3)
        rotation = self.orientation @ current.T
        angle_axis = np.zeros(3)
        mujoco.mju_mat2Quat(quat := np.zeros(4), rotation.flatten())
        mujoco.mju_quat2Vel(angle_axis, quat, 1.0)
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, jacr, ee)
        jac = np.vstack([jacp[:, :7], jacr[:, :7]])
        twist = np.concatenate([velocity, angle_axis * phase.orient / dt])
        qdot = _solve(jac, twist)
        # the arm's one spare degree of freedom keeps the joints away from their limits (the wrist's sixth
        # joint ends up against one on the way to the stove otherwise)
        low, high = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
        q = data.qpos[:7]
        centre = ((low + high) / 2 - q) / (high - low) ** 2
        null = np.eye(7) - np.linalg.pinv(jac) @ jac
        qdot += null @ (NULL_GAIN * centre)
        # a joint at its limit (the shoulder starts there) cannot follow: solve again without it
        blocked = ((q < low + 0.02) & (qdot < 0)) | ((q > high - 0.02) & (qdot > 0))
        if blocked.any():
            free = ~blocked
            qdot = np.zeros(7)
            qdot[free] = _solve(jac[:, free], twist)
        qdot[6] += phase.roll
        # the arm's actuators are position servos (force = kp (target - q)) on heavily damped joints: aim past
        # the wanted position by the torque that gravity and the damping at the wanted speed take, over kp
        kp = model.actuator_gainprm[:7, 0]
        qdot += (data.qfrc_bias[:7] + model.dof_damping[:7] * qdot) / kp / dt
        action = np.zeros(9)
        arm = qdot / ACTION_SCALE
        action[:7] = arm / max(1.0, float(np.abs(arm).max()))  # scaled, not clipped: the hand keeps its heading
        action[7:] = phase.gripper
        return np.clip(action, -1.0, 1.0)
