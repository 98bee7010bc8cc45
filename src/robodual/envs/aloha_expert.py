"""Scripted experts for the ALOHA tasks: gripper waypoints from the object poses, damped
least-squares inverse kinematics on MuJoCo's Jacobians, joint-position actions.

gym-aloha ships no expert, and ACT's waypoint expert drives mocap bodies welded to the grippers,
which MuJoCo 3.x no longer solves the way the recorded waypoints assume.  This expert works on
the joint-position scene directly:

* The **tool point** (TCP) of each gripper is a point between the fingertips
  (:data:`TCP_OFFSET` in the ``gripper_link`` frame; the tips are at 0.154 m).
* A **plan** is a list of timed gripper waypoints per arm (TCP position, orientation, gripper
  opening).  Between waypoints the TCP moves on a straight line with a smooth (cosine) time
  profile, the orientation by slerp; every control step is converted to joint targets by
  :func:`solve_ik`, warm-started from the previous step.
* **Gravity compensation**: the actuators are position servos (``kp`` 20..1600), so a joint
  target sags under gravity; the command is ``q + qfrc_bias(q) / kp`` (bias forces at rest).
* **Closed loop where precision matters** (insertion): after both objects are lifted, the plan
  is recomputed from the measured object poses in the grippers, twice, each time correcting the
  command by the measured pose error of the gripper (so steady tracking errors cancel).

:func:`solve_ik` raises ``ValueError`` (naming the target and the residual) when a pose cannot
be reached.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "TCP_OFFSET",
    "ArmKinematics",
    "Waypoint",
    "solve_ik",
    "make_expert",
    "TransferCubeExpert",
    "InsertionExpert",
    "gripper_rotation",
]

#: Tool point in the ``gripper_link`` frame (x points out of the palm, fingers close along y).
TCP_OFFSET = np.array([0.135, 0.0, 0.0])
ARM_QPOS = {"left": slice(0, 6), "right": slice(8, 14)}
ARM_ACTION = {"left": slice(0, 7), "right": slice(7, 14)}
#: Joint weights and rest posture of the expert's IK (joint order: waist, shoulder, elbow,
#: forearm_roll, wrist_angle, wrist_rotate).  Pointing a gripper down takes ``wrist_angle``
#: from -0.3 through 0, where the two roll axes line up (a wrist singularity).  Plain damped
#: least squares then spins forearm_roll and wrist_rotate by about pi in opposite directions
#: within ~10 steps (the sign set by rounding noise, so it differs between episodes) and ends in
#: the equivalent "flipped" wrist (rolls at +-pi, wrist_angle negated).  Weighting the rolls
#: down and pulling them to 0 in the null space keeps them within a few tenths of a radian.
ROLL_SCALE = np.array([1.0, 1.0, 1.0, 0.1, 1.0, 0.1])
ROLL_REST = np.array([np.nan, np.nan, np.nan, 0.0, np.nan, 0.0])


def _mj():
    import mujoco

    return mujoco


# ---------------------------------------------------------------------------------- rotations
def gripper_rotation(pointing, closing) -> np.ndarray:
    """Rotation (columns = gripper x, y, z in world) with x along ``pointing`` and y (the
    fingers' closing axis) as close as possible to ``closing``."""
    x = np.asarray(pointing, float)
    x = x / np.linalg.norm(x)
    y = np.asarray(closing, float)
    y = y - x * (x @ y)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _mat2quat(R) -> np.ndarray:
    q = np.zeros(4)
    _mj().mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _quat2mat(q) -> np.ndarray:
    R = np.zeros(9)
    _mj().mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


def _rot_error(R_target, R) -> np.ndarray:
    """World-frame rotation vector taking ``R`` to ``R_target``."""
    mj = _mj()
    qt, qc = _mat2quat(R_target), _mat2quat(R)
    qerr = np.zeros(4)
    neg = np.zeros(4)
    mj.mju_negQuat(neg, qc)
    mj.mju_mulQuat(qerr, qt, neg)
    if qerr[0] < 0:
        qerr = -qerr
    v = np.zeros(3)
    mj.mju_quat2Vel(v, qerr, 1.0)
    return v


def _slerp(R0, R1, s: float) -> np.ndarray:
    if s <= 0:
        return R0
    if s >= 1:
        return R1
    v = _rot_error(R1, R0)
    angle = np.linalg.norm(v)
    if angle < 1e-9:
        return R1
    mj = _mj()
    q = np.zeros(4)
    mj.mju_axisAngle2Quat(q, v / angle, angle * s)
    return _quat2mat(q) @ R0


# ---------------------------------------------------------------------------------- IK
class ArmKinematics:
    """Forward kinematics, Jacobians and gravity bias of one arm on a private ``MjData``."""

    def __init__(self, model, side: str, tcp_offset=TCP_OFFSET):
        mj = _mj()
        if side not in ARM_QPOS:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self.model, self.side = model, side
        self.data = mj.MjData(model)
        self.body = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, f"vx300s_{side}/gripper_link")
        self.qidx = np.arange(ARM_QPOS[side].start, ARM_QPOS[side].stop)
        self.dofs = self.qidx.copy()  # no free joints before the arms: dof index == qpos index
        self.lo = model.jnt_range[self.qidx, 0].copy()
        self.hi = model.jnt_range[self.qidx, 1].copy()
        self.kp = np.array([model.actuator_gainprm[a, 0] for a in self._actuators()])
        self.tcp_offset = np.asarray(tcp_offset, float)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _actuators(self) -> list[int]:
        m = self.model
        out = []
        for j in self.qidx:
            ids = [a for a in range(m.nu) if m.actuator_trnid[a, 0] == j]
            out.append(ids[0])
        return out

    def set_q(self, q, full_qpos=None) -> None:
        mj = _mj()
        if full_qpos is not None:
            self.data.qpos[:] = full_qpos
        self.data.qpos[self.qidx] = q
        mj.mj_kinematics(self.model, self.data)
        mj.mj_comPos(self.model, self.data)

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation) of the TCP for the last ``set_q``."""
        R = self.data.xmat[self.body].reshape(3, 3).copy()
        return self.data.xpos[self.body] + R @ self.tcp_offset, R

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        self.set_q(q)
        return self.tcp()

    def jacobian(self, point) -> np.ndarray:
        _mj().mj_jac(self.model, self.data, self._jacp, self._jacr, np.asarray(point, float), self.body)
        return np.vstack([self._jacp[:, self.dofs], self._jacr[:, self.dofs]])

    def gravity_command(self, q) -> np.ndarray:
        """Joint targets that make the position servos hold ``q`` against gravity at rest."""
        mj = _mj()
        self.data.qvel[:] = 0
        self.set_q(q)
        bias = np.zeros(self.model.nv)
        mj.mj_rne(self.model, self.data, 0, bias)
        return np.asarray(q) + bias[self.dofs] / self.kp


def solve_ik(
    arm: ArmKinematics,
    pos,
    rot,
    q0,
    *,
    name: str = "target",
    tol_pos: float = 1e-3,
    tol_rot: float = 1e-2,
    max_iter: int = 200,
    damping: float = 1e-2,
    rot_weight: float = 0.3,
    strict: bool = True,
    joint_scale=None,
    rest=None,
    rest_gain: float = 1.0,
) -> np.ndarray:
    """Joint positions (6) that put ``arm``'s TCP at ``pos`` with orientation ``rot``.

    Damped least squares ``dq = J^T (J J^T + lambda^2 I)^-1 e`` on the position error and the
    rotation-vector error (weighted by ``rot_weight`` m/rad), steps capped at 0.2 rad, joints
    clipped to their limits, starting from ``q0``.  Raises ``ValueError`` naming ``name``, the
    target and the residual when it does not converge within ``max_iter`` iterations
    (``strict=False``: return the best joint positions found instead).

    ``joint_scale`` (6, optional) weights the joints (``dq = S J_S^+ e`` with ``J_S = J S``): a
    joint with a small scale moves only where the others cannot do the job.  ``rest`` (6,
    optional, NaN = free) pulls the joints toward a posture in the null space of the task
    (``(I - J^+ J) rest_gain (rest - q)``).  Together they keep the arm out of the wrist flip
    described at :data:`ROLL_SCALE`.
    """
    pos = np.asarray(pos, float)
    rot = np.asarray(rot, float)
    q = np.clip(np.asarray(q0, float).copy(), arm.lo, arm.hi)
    W = np.r_[np.ones(3), np.full(3, rot_weight)]
    S = np.ones(6) if joint_scale is None else np.asarray(joint_scale, float)
    rest = None if rest is None else np.asarray(rest, float)
    ep = er = np.inf
    for _ in range(max_iter):
        p, R = arm.fk(q)
        e_p = pos - p
        e_r = _rot_error(rot, R)
        ep, er = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
        if ep < tol_pos and er < tol_rot:
            return q
        J = arm.jacobian(p) * W[:, None]
        e = np.r_[e_p, e_r] * W
        Js = J * S[None, :]
        Jp = S[:, None] * (Js.T @ np.linalg.inv(Js @ Js.T + damping**2 * np.eye(6)))
        dq = Jp @ e
        if rest is not None:
            pull = np.where(np.isnan(rest), 0.0, rest_gain * (np.nan_to_num(rest) - q))
            dq = dq + (np.eye(6) - Jp @ J) @ pull
        n = np.abs(dq).max()
        if n > 0.2:
            dq *= 0.2 / n
        q = np.clip(q + dq, arm.lo, arm.hi)
    if not strict:
        return q
    raise ValueError(
        f"IK for {arm.side} arm {name} did not converge: target position {np.round(pos, 4).tolist()} "
        f"is unreachable (residual {ep * 1000:.1f} mm, {np.degrees(er):.1f} deg after {max_iter} iterations)"
    )


# ---------------------------------------------------------------------------------- plans
@dataclass
class Waypoint:
    t: int  #: control step at which the TCP is at this pose
    pos: np.ndarray
    rot: np.ndarray
    gripper: float  #: normalized opening (1 open, 0 closed) from this step on


@dataclass
class ArmPlan:
    waypoints: list[Waypoint] = field(default_factory=list)

    def add(self, t, pos, rot, gripper) -> "ArmPlan":
        self.waypoints.append(Waypoint(int(t), np.asarray(pos, float), np.asarray(rot, float), float(gripper)))
        return self

    def at(self, t: int) -> tuple[np.ndarray, np.ndarray, float]:
        wps = self.waypoints
        if t <= wps[0].t:
            return wps[0].pos, wps[0].rot, wps[0].gripper
        for a, b in zip(wps, wps[1:]):
            if t <= b.t:
                s = (t - a.t) / max(1, b.t - a.t)
                s = 0.5 - 0.5 * np.cos(np.pi * s)  # smooth start and stop
                return a.pos + s * (b.pos - a.pos), _slerp(a.rot, b.rot, s), a.gripper
        last = wps[-1]
        return last.pos, last.rot, last.gripper


class _Expert:
    """Base: turns per-arm plans into joint-position actions, one step at a time."""

    #: steps of a stage after which the plan is recomputed from the measured state
    replan_steps: tuple[int, ...] = ()

    def __init__(self, env):
        self.env = env
        model = env.model
        self.arms = {s: ArmKinematics(model, s) for s in ("left", "right")}
        q = env.data.qpos
        self.q = {s: q[ARM_QPOS[s]].copy() for s in self.arms}
        self.start = {s: self.arms[s].fk(self.q[s]) for s in self.arms}
        self.plans: dict[str, ArmPlan] = self.plan()
        self.commanded: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def plan(self) -> dict[str, ArmPlan]:  # pragma: no cover - abstract
        raise NotImplementedError

    def replan(self, t: int) -> None:
        pass

    def action(self, t: int) -> np.ndarray:
        if t in self.replan_steps:
            self.replan(t)
        a = np.zeros(14)
        for side, arm in self.arms.items():
            pos, rot, grip = self.plans[side].at(t + 1)  # target for the state after this step
            self.q[side] = solve_ik(arm, pos, rot, self.q[side], name=f"waypoint at step {t + 1}",
                                   max_iter=30, strict=False, joint_scale=ROLL_SCALE, rest=ROLL_REST)
            self.commanded[side] = (pos, rot)
            a[ARM_ACTION[side]] = np.r_[arm.gravity_command(self.q[side]), grip]
        return a

    # helpers
    def tcp_now(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        arm = self.arms[side]
        arm.set_q(self.env.data.qpos[ARM_QPOS[side]])
        return arm.tcp()

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.env.data.body(name)
        return b.xpos.copy(), b.xmat.reshape(3, 3).copy()


DOWN = np.array([0.0, 0.0, -1.0])


class TransferCubeExpert(_Expert):
    """Right arm grasps the cube from above and lifts it to a meeting point; the left arm comes
    in horizontally from the left and closes on the cube's lower half; the right arm lets go."""

    meet = np.array([0.0, 0.5, 0.25])

    def plan(self) -> dict[str, ArmPlan]:
        box, _ = self.body_pose("box")
        c = box.copy()
        c[2] = 0.02  # resting height of the cube centre (half size 0.02)
        r_down = gripper_rotation(DOWN, [0, -1, 0])
        l_side = gripper_rotation([1, 0, 0], [0, 1, 0])
        right, left = ArmPlan(), ArmPlan()
        p0, R0 = self.start["right"]
        grasp = c + [0, 0, 0.012]
        held = self.meet + [0, 0, 0.012]  # cube centre at the meeting point
        right.add(0, p0, R0, 1).add(70, c + [0, 0, 0.10], r_down, 1).add(110, grasp, r_down, 1)
        right.add(130, grasp, r_down, 0).add(190, held, r_down, 0).add(285, held, r_down, 0)
        right.add(300, held, r_down, 1).add(340, held + [0.0, 0, 0.10], r_down, 1)
        p0, R0 = self.start["left"]
        low = self.meet + [0.0, 0, -0.022]
        left.add(0, p0, R0, 1).add(150, low + [-0.12, 0, 0], l_side, 1).add(230, low, l_side, 1)
        left.add(260, low, l_side, 0).add(300, low, l_side, 0).add(340, low + [-0.08, 0, 0], l_side, 0)
        return {"left": left, "right": right}


class InsertionExpert(_Expert):
    """Both arms grasp from above (right: the peg near its +x end; left: the socket near its -x
    end), lift, bring the peg's free end in front of the socket's opening, align it with the
    socket's axis from the measured poses and push it in until it touches the pin."""

    meet = np.array([-0.06, 0.5, 0.2])  # socket centre when presented
    replan_steps = (200, 250)
    gap = 0.03  # distance of the peg end in front of the opening before insertion
    depth = 0.028  # how far the peg end goes past the opening (the pin starts at 0.02 inside)

    def plan(self) -> dict[str, ArmPlan]:
        peg, _ = self.body_pose("peg")
        sock, _ = self.body_pose("socket")
        peg[2], sock[2] = 0.01, 0.022  # resting heights
        self.r_down = gripper_rotation(DOWN, [0, -1, 0])
        self.l_down = gripper_rotation(DOWN, [0, 1, 0])
        right, left = ArmPlan(), ArmPlan()
        gp = peg + [0.03, 0, 0.012]
        gs = sock + [-0.03, 0, 0.012]
        self.grasp_peg_off = gp - peg  # TCP relative to the object centre
        self.grasp_sock_off = gs - sock
        p0, R0 = self.start["right"]
        right.add(0, p0, R0, 1).add(70, gp + [0, 0, 0.1], self.r_down, 1).add(110, gp, self.r_down, 1)
        right.add(130, gp, self.r_down, 0)
        p0, R0 = self.start["left"]
        left.add(0, p0, R0, 1).add(70, gs + [0, 0, 0.1], self.l_down, 1).add(110, gs, self.l_down, 1)
        left.add(130, gs, self.l_down, 0)
        # lift and present (open loop, from the nominal grasp offsets)
        sock_at = self.meet
        peg_at = sock_at + [0.12 + self.gap + 0.02, 0, 0]
        left.add(200, sock_at + self.grasp_sock_off, self.l_down, 0).add(400, sock_at + self.grasp_sock_off, self.l_down, 0)
        right.add(160, gp + [0, 0, 0.1], self.r_down, 0)
        right.add(200, peg_at + self.grasp_peg_off, self.r_down, 0).add(400, peg_at + self.grasp_peg_off, self.r_down, 0)
        return {"left": left, "right": right}

    def _peg_target(self, inside: float) -> tuple[np.ndarray, np.ndarray]:
        """Peg pose whose -x end is ``inside`` m past the socket's +x opening, on its axis."""
        s_pos, s_R = self.body_pose("socket")
        return s_pos + s_R @ np.array([0.06 + 0.06 - inside, 0, 0]), s_R

    def _gripper_for(self, side, obj, obj_target) -> tuple[np.ndarray, np.ndarray]:
        """Command that moves ``obj`` (held by ``side``) to ``obj_target``, correcting the
        command by the gripper's measured tracking error."""
        o_pos, o_R = self.body_pose(obj)
        t_pos, t_R = obj_target
        g_pos, g_R = self.tcp_now(side)
        # desired actual gripper pose: keep the grasp (object in gripper) fixed
        rel_R = o_R.T @ g_R
        rel_p = o_R.T @ (g_pos - o_pos)
        want_R = t_R @ rel_R
        want_p = t_pos + t_R @ rel_p
        # correct the last command by the tracking error (actual vs commanded)
        c_pos, c_R = self.commanded[side]
        err_p = c_pos - g_pos
        err_R = c_R @ g_R.T
        return want_p + err_p, err_R @ want_R

    def replan(self, t: int) -> None:
        right = self.plans["right"]
        cur = right.at(t)
        right.waypoints = [w for w in right.waypoints if w.t < t]
        right.add(t, cur[0], cur[1], 0)
        if t == self.replan_steps[0]:
            pre = self._gripper_for("right", "peg", self._peg_target(-self.gap))
            right.add(t + 35, pre[0], pre[1], 0).add(t + 50, pre[0], pre[1], 0)
        else:
            pre = self._gripper_for("right", "peg", self._peg_target(-self.gap))
            ins = self._gripper_for("right", "peg", self._peg_target(self.depth))
            right.add(t + 15, pre[0], pre[1], 0).add(t + 75, ins[0], ins[1], 0).add(400, ins[0], ins[1], 0)


def make_expert(env) -> _Expert:
    """The scripted expert for ``env``'s task, planned from its current (just reset) state."""
    return {"transfer_cube": TransferCubeExpert, "insertion": InsertionExpert}[env.task](env)
