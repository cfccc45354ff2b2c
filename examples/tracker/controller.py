"""Whole-body inverse-dynamics tracking controller for the G1 (Pinocchio + proxsuite).

One QP per control tick, decision variables ``x = [a (35), f (24)]``: the
generalised acceleration and a 3D force at each of the four sole corners of
both feet (forces at the corners of a rectangle are the standard linearisation
of a foot wrench with its CoP inside the sole, so no separate CoP rows are
needed). Constraints:

* floating-base dynamics (6 rows): ``M_u a + h_u = J_cu^T f``;
* contact feet do not accelerate (6 rows each): ``J_foot a + Jdot v = -k v_foot``;
* linearised friction pyramids ``|f_x|, |f_y| <= mu f_z``, ``0 <= f_z <= f_max``
  (``f_z = 0`` for feet not in contact);
* joint torque limits: ``|M_a a + h_a + D v - J_ca^T f| <= 0.95 tau_max``;
* joint position limits as acceleration bounds (stop within 0.1 s).

Weighted tasks (least squares): CoM (from the reference, shifted to the robot's
actual support and clamped into the support polygon), pelvis orientation, the
swing foot, and the reference joint angles as a posture task. The QP returns
``a*`` and ``tau*``; between QP ticks a joint PD around the QP's own predicted
trajectory (``q0 + v0 t + a* t^2 / 2``) runs at the physics rate, so model error
and contact transients are corrected at 500 Hz instead of once per tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import sim

MU = 0.6  # friction used by the QP (MuJoCo floor: 1.0), margin for the pyramid
F_MAX = 800.0  # N per sole corner
TAU_MARGIN = 0.95
LIMIT_HORIZON = 0.1  # s
W_SOFT_CONTACT = 1e4  # weight of the contact-foot accelerations when the hard QP is infeasible


@dataclass(frozen=True)
class Gains:
    """Task gains (1/s^2 for kp, 1/s for kd) and weights."""

    kp_com: float = 60.0
    kd_com: float = 15.0
    kp_ori: float = 100.0
    kd_ori: float = 20.0
    kp_foot: float = 200.0
    kd_foot: float = 28.0
    kp_post: float = 150.0
    kd_post: float = 24.0
    w_com: float = 5000.0
    w_ori: float = 20.0
    w_com_z: float = 100.0
    w_torso: float = 20.0
    w_foot: float = 500.0
    w_post_leg: float = 0.3
    w_post_upper: float = 3.0
    w_reg_a: float = 1e-4
    w_reg_f: float = 1e-5
    w_ang: float = 200.0  # weight of the centroidal angular-momentum task (jump takeoff only)
    k_contact: float = 20.0  # 1/s, damping of residual contact-foot velocity
    kp_flat: float = 100.0  # 1/s^2, rotates a contact foot flat onto the floor


def low_level_gains() -> tuple[np.ndarray, np.ndarray]:
    """Joint PD gains for the 500 Hz loop, (29,) N m/rad and (29,) N m s/rad.

    The BeyondMimic recipe: stiffness = armature * w^2, damping = 2 zeta armature w,
    w = 2 pi 10 rad/s, zeta = 2; reflected inertia dominates the joint's own
    inertia, so this gives every joint about the same 10 Hz bandwidth.
    """
    arm = sim.armature()
    w = 2 * np.pi * 10.0
    return arm * w**2, 2 * 2.0 * arm * w


class WholeBodyQP:
    """Builds and solves the inverse-dynamics QP for one state and reference.

    Args:
        model: Pinocchio model from :func:`sim.build_pinocchio`.
        gains: task gains and weights.
    """

    def __init__(self, model, gains: Gains | None = None):
        import pinocchio as pin

        self.pin = pin
        self.model = model
        self.data = model.createData()
        self.gains = gains or Gains()
        self.tau_max = sim.effort_limits() * TAU_MARGIN
        self.q_lo = model.lowerPositionLimit[7:] + 0.01
        self.q_hi = model.upperPositionLimit[7:] - 0.01
        self.foot_ids = [model.getFrameId(n) for n in sim.FOOT_FRAMES]
        self.pelvis_id = model.getFrameId("pelvis")
        self.torso_id = model.getFrameId("torso_link")
        self.nv = model.nv
        self.nx = self.nv + 24
        names = sim.joint_names()
        self.upper = np.array([not (("hip" in n) or ("knee" in n) or ("ankle" in n)) for n in names])
        self._qp = None

    # -- kinematic helpers -------------------------------------------------
    def foot_jacobians(self, q, v):
        """Foot frame 6D Jacobians and drifts (LOCAL_WORLD_ALIGNED), computed at (q, v)."""
        pin, m, d = self.pin, self.model, self.data
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J, drift, vel = [], [], []
        for fid in self.foot_ids:
            Jf = pin.getFrameJacobian(m, d, fid, rf)
            acc = pin.getFrameClassicalAcceleration(m, d, fid, rf)
            J.append(Jf)
            drift.append(np.concatenate([acc.linear, acc.angular]))
            vel.append(Jf @ v)
        return J, drift, vel

    def solve(self, q, v, target: "Target"):
        """Solve the QP.

        Args:
            q: (36,) Pinocchio configuration; v: (35,) velocity.
            target: what to track this tick.

        Returns:
            ``(a, tau, f, ok)``: (35,) acceleration, (29,) torque, (24,) sole
            forces (N, world frame), and whether the solver converged.
        """
        pin, m, d, g = self.pin, self.model, self.data, self.gains
        nv, nx = self.nv, self.nx
        pin.computeAllTerms(m, d, q, v)
        pin.forwardKinematics(m, d, q, v, np.zeros(nv))
        pin.updateFramePlacements(m, d)
        M = d.M.copy()
        M = np.triu(M) + np.triu(M, 1).T
        h = d.nle.copy()
        pin.centerOfMass(m, d, q, v, np.zeros(nv))
        com, vcom, com_drift = d.com[0].copy(), d.vcom[0].copy(), d.acom[0].copy()
        Jcom = pin.jacobianCenterOfMass(m, d, q, False)
        Jfeet, drifts, vfeet = self.foot_jacobians(q, v)

        # Point-contact Jacobians of the sole corners (world-aligned, linear part).
        Jc = np.zeros((24, nv))
        for k, fid in enumerate(self.foot_ids):
            R = d.oMf[fid].rotation
            for i, p in enumerate(sim.SOLE_POINTS):
                Jf = Jfeet[k]
                r = R @ p
                # v_point = v_lin + w x r  ->  J_lin - [r]x J_ang
                rx = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
                Jc[12 * k + 3 * i: 12 * k + 3 * i + 3] = Jf[:3] - rx @ Jf[3:]

        # Cost: sum_i w_i |A_i x - b_i|^2.
        rows_A, rows_b, rows_w = [], [], []

        def task(A_a, b, w):
            A = np.zeros((A_a.shape[0], nx))
            A[:, :nv] = A_a
            rows_A.append(A)
            rows_b.append(b)
            rows_w.append(np.broadcast_to(w, (A_a.shape[0],)))

        ddc = g.kp_com * (target.com - com) + g.kd_com * (target.vcom - vcom)
        if target.com_acc is not None:
            # (2,): capture-point law from the tracker (CoP-feasible); (3,): the whole CoM
            # acceleration (jump takeoff and landing, see Tracker flight="jump").
            ddc[: len(target.com_acc)] = target.com_acc
        if not target.contact.any():
            # Ballistic flight: with no contact force the floating-base rows already fix the
            # CoM acceleration to gravity; a CoM task could only be met by nothing and would
            # only bias the internal motion.
            ddc = None
        else:
            w_z = g.w_com_z if target.w_com_z is None else target.w_com_z
            task(Jcom, ddc - com_drift, np.array([g.w_com, g.w_com, w_z]))
        if target.dL is not None:
            # Rate of the centroidal angular momentum (N m): Ag_ang a + dAg_ang v = dL.
            pin.computeCentroidalMapTimeVariation(m, d, q, v)
            task(d.Ag[3:], target.dL - d.dAg[3:] @ v, g.w_ang if target.w_ang is None else target.w_ang)

        # Pelvis and torso orientation: tracking the torso too lets the hips carry the
        # trunk instead of the weak (35 N m) waist roll/pitch motors.
        for fid, R_des, w in ((self.pelvis_id, target.pelvis_rot, g.w_ori), (self.torso_id, target.torso_rot, g.w_torso)):
            Jp = pin.getFrameJacobian(m, d, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            accp = pin.getFrameClassicalAcceleration(m, d, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            e_ori = pin.log3(R_des @ d.oMf[fid].rotation.T)
            task(Jp[3:], g.kp_ori * e_ori - g.kd_ori * (Jp[3:] @ v) - accp.angular, w)

        for k in range(2):
            if target.contact[k]:
                continue
            fid = self.foot_ids[k]
            oMf = d.oMf[fid]
            e_pos = target.foot_pos[k] - oMf.translation
            e_rot = pin.log3(target.foot_rot[k] @ oMf.rotation.T)
            e = np.concatenate([e_pos, e_rot])
            b = g.kp_foot * e + g.kd_foot * (np.concatenate([target.foot_vel[k], np.zeros(3)]) - vfeet[k])
            task(Jfeet[k], b - drifts[k], g.w_foot)

        A_post = np.zeros((29, nv))
        A_post[:, 6:] = np.eye(29)
        b_post = g.kp_post * (target.q[7:] - q[7:]) + g.kd_post * (target.v[6:] - v[6:])
        task(A_post, b_post, np.where(self.upper, g.w_post_upper, g.w_post_leg))

        A = np.vstack(rows_A)
        b = np.concatenate(rows_b)
        w = np.concatenate(rows_w)
        H = (A * w[:, None]).T @ A
        c = -(A * w[:, None]).T @ b
        H[np.arange(nv), np.arange(nv)] += g.w_reg_a
        H[np.arange(nv, nx), np.arange(nv, nx)] += g.w_reg_f

        # Equalities: floating-base dynamics and contact-foot accelerations.
        Aeq = np.zeros((18, nx))
        beq = np.zeros(18)
        Aeq[:6, :nv] = M[:6]
        Aeq[:6, nv:] = -Jc[:, :6].T
        beq[:6] = -h[:6]
        for k in range(2):
            if target.contact[k]:
                # Zero linear acceleration; angular acceleration that lays a foot resting on an
                # edge flat (a tilted foot has fewer real contact points than the QP assumes).
                Rf = d.oMf[self.foot_ids[k]].rotation
                yaw = np.arctan2(Rf[1, 0], Rf[0, 0])
                R_flat = pin.rpy.rpyToMatrix(0.0, 0.0, yaw)
                des = -g.k_contact * vfeet[k]
                des[3:] += g.kp_flat * pin.log3(R_flat @ Rf.T)
                Aeq[6 + 6 * k: 12 + 6 * k, :nv] = Jfeet[k]
                beq[6 + 6 * k: 12 + 6 * k] = des - drifts[k]

        # Inequalities l <= C x <= u: torque limits, friction, normal-force bounds.
        damping = np.full(29, sim.JOINT_DAMPING)
        C_tau = np.zeros((29, nx))
        C_tau[:, :nv] = M[6:]
        C_tau[:, nv:] = -Jc[:, 6:].T
        tau0 = h[6:] + damping * v[6:]
        C_fr = np.zeros((40, nx))
        l_fr = np.full(40, -np.inf)
        u_fr = np.zeros(40)
        for pt in range(8):
            base = nv + 3 * pt
            rr = 5 * pt
            C_fr[rr, [base, base + 2]] = [1, -MU]
            C_fr[rr + 1, [base, base + 2]] = [-1, -MU]
            C_fr[rr + 2, [base + 1, base + 2]] = [1, -MU]
            C_fr[rr + 3, [base + 1, base + 2]] = [-1, -MU]
            C_fr[rr + 4, base + 2] = 1
            l_fr[rr + 4] = 0.0
            u_fr[rr + 4] = F_MAX if (target.contact[pt // 4] and target.points[pt]) else 0.0
        # Joint limits as acceleration bounds: stop at the limit within LIMIT_HORIZON.
        C_q = np.zeros((29, nx))
        C_q[:, 6:nv] = np.eye(29)
        hz = LIMIT_HORIZON
        l_q = 2.0 * (self.q_lo - q[7:] - v[6:] * hz) / hz**2
        u_q = 2.0 * (self.q_hi - q[7:] - v[6:] * hz) / hz**2
        l_q, u_q = np.minimum(l_q, u_q), np.maximum(l_q, u_q)
        C = np.vstack([C_tau, C_fr, C_q])
        lo = np.concatenate([-self.tau_max - tau0, l_fr, l_q])
        up = np.concatenate([self.tau_max - tau0, u_fr, u_q])

        x, ok = self._solve_qp(H, c, Aeq, beq, C, lo, up)
        if not ok:
            # Infeasible (typically joint-limit braking or the foot-flattening term fighting
            # the torque limits): keep the floating-base dynamics, friction and torque limits
            # hard, move the contact-foot accelerations into the cost and drop the joint-limit rows.
            Ac, bc = Aeq[6:], beq[6:]
            H2 = H + W_SOFT_CONTACT * Ac.T @ Ac
            c2 = c - W_SOFT_CONTACT * Ac.T @ bc
            n_ineq = C_tau.shape[0] + C_fr.shape[0]
            x, ok = self._solve_qp(H2, c2, Aeq[:6], beq[:6], C[:n_ineq], lo[:n_ineq], up[:n_ineq])
        a, f = x[:nv], x[nv:]
        self.last = {"ddc": ddc, "com_acc": Jcom @ a + com_drift}  # for diagnostics
        tau = C_tau[:, :] @ x + tau0
        return a, tau, f, bool(ok)

    def _solve_qp(self, H, c, Aeq, beq, C, lo, up):
        from proxsuite import proxqp

        qp = proxqp.dense.QP(H.shape[0], Aeq.shape[0], C.shape[0])
        qp.settings.eps_abs = 1e-6
        qp.settings.max_iter = 300  # a stuck solve counts as a failure instead of stalling the loop
        # proxsuite's default infeasibility tolerances (1e-4) flag ~13 % of these problems
        # infeasible although they are feasible (forces ~1e2 N next to accelerations ~1e0:
        # badly scaled certificates); every one of them solves at 1e-10.
        qp.settings.eps_primal_inf = 1e-10
        qp.settings.eps_dual_inf = 1e-10
        qp.settings.verbose = False
        qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
        qp.init(H, c, Aeq, beq, C, lo, up)
        qp.solve()
        self.last_status = qp.results.info.status
        x = qp.results.x
        ok = qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED and np.all(np.isfinite(x))
        return x, bool(ok)


@dataclass(frozen=True)
class Target:
    """Per-tick task targets (world frame, SI units).

    Attributes:
        q: (36,) reference configuration (posture task uses ``q[7:]``).
        v: (35,) reference velocity (posture uses ``v[6:]``).
        com, vcom: (3,) CoM position (m) and velocity (m/s) target.
        pelvis_rot, torso_rot: (3, 3) pelvis and torso orientation targets.
        foot_pos, foot_rot, foot_vel: per foot (2, 3), (2, 3, 3), (2, 3) targets.
        contact: (2,) bool, left/right foot in contact.
        points: (8,) bool, sole corners (left 4, right 4) touching the floor; only these
            may carry force.
        com_acc: (2,) horizontal CoM acceleration (m/s^2) to track instead of the PD on
            ``com``/``vcom`` (the tracker's capture-point law), or (3,) the whole CoM
            acceleration; None: PD.
        w_com_z: weight of the vertical CoM task (None: ``Gains.w_com_z``).
        dL: (3,) desired rate of the centroidal angular momentum (N m), tracked with
            ``Gains.w_ang``; None: no angular-momentum task.
        w_ang: (3,) per-axis weights of the ``dL`` task (None: ``Gains.w_ang`` on all three).

    With no foot in contact the QP is a ballistic flight: no contact force, so its
    floating-base rows make the centroidal momentum change by gravity only, and the CoM
    task is dropped.
    """

    q: np.ndarray
    v: np.ndarray
    com: np.ndarray
    vcom: np.ndarray
    pelvis_rot: np.ndarray
    torso_rot: np.ndarray
    foot_pos: np.ndarray
    foot_rot: np.ndarray
    foot_vel: np.ndarray
    contact: np.ndarray
    points: np.ndarray
    com_acc: np.ndarray | None = None
    w_com_z: float | None = None
    dL: np.ndarray | None = None
    w_ang: np.ndarray | None = None
