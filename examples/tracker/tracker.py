"""Closed-loop tracking of a 50 fps reference in MuJoCo: the streaming ``Tracker`` and ``track``.

Per 50 Hz reference frame the tracker runs ``PHYSICS_PER_FRAME = 10`` physics
steps (500 Hz). Every ``qp_every`` physics steps it re-solves the whole-body QP
(:mod:`.controller`); on every physics step it applies ``tau* + Kp (q_des - q) +
Kd (v_des - v)``, with ``q_des, v_des`` the QP's predicted joint trajectory,
clipped at the URDF effort limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from . import reference as refmod
from . import sim
from .controller import Gains, Target, WholeBodyQP, low_level_gains
from .schedule import FlightSchedule, mean_yaw, rotate_frame_z, wrap, yaw_of

PHYSICS_PER_FRAME = 10
FALL_HEIGHT = 0.3  # m, pelvis height below which the robot has fallen (paper: base height > 0.3 m)
REF_CONTACT_HEIGHT = 0.04  # m, reference sole height below which a foot is in contact
REF_CONTACT_SPEED = 0.5  # m/s
ACT_CONTACT_HEIGHT = 0.015  # m, actual sole height that counts as touching the floor
POINT_CONTACT_HEIGHT = 0.006  # m, a sole corner below this may carry force
LANDING_HEIGHT = 0.04  # m, a reference-contact foot this close to the floor is landing
LIFT_MARGIN = 0.01  # m, capture point must be this far inside the support before a foot lifts
POLYGON_MARGIN = 0.05  # m, CoM target kept this far inside the support polygon (at 0.04 asap_APT_level2 tips over its toes)
SOLE_CENTER = np.array([0.035, 0.0, -0.035])
COP_MARGIN = -0.02  # m, the CoP the CoM law asks for may lie this far outside the contact polygon (negative: outside)
K_DCM = 4.0  # 1/s, convergence rate of the capture point (DCM) to its target
OFFSET_RATE = 0.3  # m/s, fastest drift of the reference-to-robot xy offset
SWING_SPEED = 1.0  # m/s, fastest swing-foot target; a foot held down then released catches up at this speed
MAX_TORSO_LEAN = np.radians(20.0)  # rad, torso targets tilted further are tilted back (waist pitch is 35 N m)
PELVIS_MIN_HEIGHT = 0.5  # m, reference squats below this raise the CoM target by the deficit
PENETRATION_RATE = 0.5  # m/s, fastest change of the raise that lifts reference feet out of the floor
PIVOT_RATE = 2.0  # rad/s, fastest turn of the reference heading toward the robot's stance feet
PIVOT_MIN_RATE = 1.0  # rad/s, slower stance-foot turns of the reference are left alone
LANDING_BLEND_FRAMES = 15  # frames (0.3 s) over which joint targets go from the held takeoff pose to the reference
PREVIEW_FRAMES = 25  # frames (0.5 s) of the reference looked ahead for a foot's next touchdown
SWING_REACH_SLACK = 0.05  # m, a swing foot may land this much beyond SWING_SPEED x time to touchdown
FLIGHT_MODES = ("hold", "jump")
GRAVITY = 9.81  # m/s^2
PUSH_FRAMES = 10  # frames (0.2 s) before a reference takeoff in which the CoM velocity is driven to the takeoff velocity
K_PUSH = 10.0  # 1/s, CoM velocity gain of the takeoff push
K_MOMENTUM = 10.0  # 1/s, centroidal angular-momentum gain of the takeoff push
TAKEOFF_MIN_VZ = 0.25  # m/s, slower upward CoM at the reference takeoff: the jump is given up (v4 hold)
MAX_TAKEOFF_VXY = 0.8  # m/s, horizontal takeoff speed asked at most (asap_jump_forward_level5's arc needs 2.4)
MAX_TAKEOFF_VXY_LEVEL = 0.3  # m/s, the same with level_takeoff (a shorter flight needs less; less sideways push, less roll)
MAX_TAKEOFF_VZ = 1.6  # m/s, vertical takeoff speed asked at most (a 13 cm CoM rise)
PEAK_DROP = 0.05  # m/s, a pushing CoM this much slower than its peak upward speed takes off
LEAVE_TIMEOUT = 5  # frames: feet released for takeoff that never left the floor count as landed
LAND_FRAMES = 8  # frames (0.16 s) of landing impedance after a touchdown
KP_LAND, KD_LAND = 40.0, 25.0  # 1/s^2, 1/s: CoM height PD of the landing (damping ratio ~2)
LEG_PD_SOFT = 0.1  # scale of the leg joints' PD gains in the robot's flight and the first SOFT_FRAMES after touchdown
SOFT_FRAMES = 8  # frames (LAND_FRAMES; 2 left the second foot's touchdown clipping the torque)
LAND_SINK = 0.05  # m, land_on_takeoff: the CoM height target after a touchdown is at most this below the touchdown height
LANDING_CAPTURE = 1.0  # fraction of the capture-point offset c_dot / omega the landing feet are moved by
AIRBORNE_HEIGHT = 0.01  # m, a foot whose lowest sole point is above this is off the floor
FOLLOW_SLACK = 3  # frames: a robot airborne this close to a reference flight follows it (TrackResult.flights_followed)
W_ANG_LEVEL = 5000.0  # weight of the roll/pitch angular-momentum rate in the takeoff push (v6; v5: Gains.w_ang 200)
HOVER_SPEED = 0.5  # m/s, a contact foot hovering above the floor after a landing is put down at this speed
SWING_LAND_HEIGHT = 0.15  # m, after a touchdown a foot up to this high is put straight down (land_on_takeoff)
TUCK_HEIGHT = 0.05  # m, land_on_takeoff: feet raised this much relative to the CoM while the robot's CoM rises
HOVER_PRESS = 0.01  # m, and toward this far below the floor
TOUCHDOWN_FORCE = 50.0  # N, normal force on a foot (MuJoCo contacts) that ends the robot's flight


@dataclass(frozen=True)
class TrackerState:
    """State after one reference frame.

    Attributes:
        q: (36,) MuJoCo order qpos: root_pos (m), root_quat_wxyz, joint_pos (rad).
        qvel: (35,) MuJoCo qvel.
        frame: index of the frame just executed (0-based).
        fallen: pelvis below 0.3 m.
        saturation: fraction of (physics step, joint) samples at the torque limit in this frame.
        qp_failures: QP solves that did not converge in this frame.
        contact: (2,) left/right contact used by the controller at the end of the frame.
        flight: the reference is in a flight phase on this frame and the robot holds its
            takeoff stance instead (``flight="hold"``, or a jump given up), see :mod:`.schedule`.
        airborne: both of the robot's feet are off the floor (lowest sole point above
            AIRBORNE_HEIGHT) at the end of the frame.
    """

    q: np.ndarray
    qvel: np.ndarray
    frame: int
    fallen: bool
    saturation: float
    qp_failures: int
    contact: np.ndarray
    flight: bool = False
    airborne: bool = False


class Tracker:
    """Streaming whole-body tracker: ``reset(q0)`` then ``step(ref_frame)`` once per 50 Hz frame.

    Args:
        qp_every: physics steps between QP solves (1 = 500 Hz QP, 10 = 50 Hz).
        gains: controller gains.
        flight_hold: handle reference flight phases (``flight``) and re-anchor the reference
            on the robot's feet (heading and position) at landing (v4); False: v3 behaviour
            (the airborne reference is tracked with the feet held down).
        flight: what the robot does in a reference flight phase. ``"jump"`` (v6, default): it
            jumps (a short hop in its takeoff stance, README v6). ``"hold"`` (v4): it stands
            on its takeoff stance. In the PUSH_FRAMES
            before the reference takeoff (known from the preview, :meth:`set_preview`) the
            CoM velocity is driven to the ballistic takeoff velocity of the reference's flight
            and the centroidal angular momentum to the reference's; at the takeoff the feet are
            released (no contact rows: the QP's momentum changes by gravity only) and track the
            reference's feet relative to the CoM, the landing pose once falling; the first foot
            on the floor (sensor) starts LAND_FRAMES of landing impedance (CoM height PD with
            damping ratio ~2, horizontal capture point to rest) and the reference is re-anchored
            on the landing feet. A robot whose CoM is not rising at TAKEOFF_MIN_VZ at the
            takeoff, or without a preview, holds as in ``"hold"``.
        level_takeoff, land_on_takeoff, hop_in_place, soft_landing: the v6 jump (``flight="jump"``
            only; all on by default, all off is v5; README, v6). ``soft_landing``: the leg joints'
            PD gains are scaled by LEG_PD_SOFT in the robot's flight and SOFT_FRAMES after the
            touchdown (the stiff PD clipped the torque at touchdowns). ``level_takeoff``: the push weighs the
            roll/pitch angular-momentum rate at W_ANG_LEVEL (v5: 200), so the robot leaves
            without tumbling momentum, and caps the horizontal takeoff speed at
            MAX_TAKEOFF_VXY_LEVEL. ``hop_in_place`` (with it): the push's horizontal CoM keeps
            the standing capture-point law, a vertical hop over the feet. ``land_on_takeoff``:
            fly and land in the reference's takeoff stance (feet centred under the CoM, level,
            flat), touchdown also from the MuJoCo contact forces, landing impedance with a CoM
            height allowance until the reference lands, a contact foot hovering above the floor
            put down (and, until the reference lands, a foot still up), feet tucked by TUCK_HEIGHT
            while rising, the reference offset kept through a bounce.
        preview_steps: with a preview (:meth:`set_preview`) let a foot lift as soon as the step is
            capturable; False (default): only once the capture point is inside the stance
            foot (v3). Tried in v4 and left off: it broke walking clips (README).
        lift_penetration, pivot_follow, landing_blend, hold_centred, pivot_cancel: v4
            changes tried on asap_CR7_level2 and left off (README, "tried and left off"):
            raise reference frames whose standing feet are below the floor; turn the
            reference heading with the robot's stance feet; blend the joint targets from the
            held pose after a landing; centre the CoM over the feet while holding through a
            flight; undo the reference's own turns of its stance feet faster than
            PIVOT_MIN_RATE (rescues asap_CR7_level2 but loses asap_shoot_level3).
    """

    def __init__(self, qp_every: int = 2, gains: Gains | None = None, flight_hold: bool = True,
                 preview_steps: bool = False, lift_penetration: bool = False, pivot_follow: bool = False,
                 landing_blend: bool = False, hold_centred: bool = False, pivot_cancel: bool = False,
                 flight: str = "jump", level_takeoff: bool = True, land_on_takeoff: bool = True,
                 hop_in_place: bool = True, soft_landing: bool = True):
        import mujoco
        import pinocchio as pin

        if not 1 <= qp_every <= PHYSICS_PER_FRAME:
            raise ValueError(f"qp_every must be in [1, {PHYSICS_PER_FRAME}]; got {qp_every}")
        if flight not in FLIGHT_MODES:
            from flowguard.errors import ConfigError

            raise ConfigError(f"flight must be one of {FLIGHT_MODES}; got {flight!r}")
        self.mujoco, self.pin = mujoco, pin
        self.flight = flight
        self.qp_every = qp_every
        self.flight_hold = bool(flight_hold)
        self.preview_steps = bool(preview_steps)
        self.lift_penetration = bool(lift_penetration)
        self.pivot_follow = bool(pivot_follow)
        self.landing_blend = bool(landing_blend)
        self.hold_centred = bool(hold_centred)
        self.pivot_cancel = bool(pivot_cancel)
        self.level_takeoff = bool(level_takeoff)
        self.land_on_takeoff = bool(land_on_takeoff)
        self.hop_in_place = bool(hop_in_place)
        self.soft_landing = bool(soft_landing)
        self.schedule = FlightSchedule()
        self.mj_model = sim.build_mujoco()
        self.mj_data = mujoco.MjData(self.mj_model)
        self.pin_model = sim.build_pinocchio()
        self.ref_data = self.pin_model.createData()
        self.qp = WholeBodyQP(self.pin_model, gains)
        self.leg_soft = np.where(self.qp.upper, 1.0, LEG_PD_SOFT)  # (29,) PD gain scale while soft_landing acts
        self.kp, self.kd = low_level_gains()
        self.tau_lim = sim.effort_limits()
        self.foot_ids = self.qp.foot_ids
        self.dt_frame = PHYSICS_PER_FRAME * sim.PHYSICS_DT

    # -- public API ----------------------------------------------------------
    def reset(self, q0, ground_align: bool = True) -> TrackerState:
        """Place the robot at rest at ``q0``.

        Args:
            q0: (36,) root_pos, root_quat_wxyz, joint_pos, or a frame dict with those keys.
            ground_align: shift z so the lowest sole point of ``q0`` touches the floor;
                the same shift is applied to every later reference frame.
        """
        qpos = self._frame_qpos(q0)
        self.z_offset = 0.0
        if ground_align:
            self.z_offset = -self._ref_sole_min(sim.mj_to_pin_q(qpos))
            qpos[2] += self.z_offset
        # Start with the feet the reference puts near the floor laid flat (as step() will).
        q = refmod.flatten_feet(self.pin_model, self.ref_data, sim.mj_to_pin_q(qpos))
        if ground_align:
            # Rest on the higher of the feet that are near the floor and let the IK bend
            # the other leg up: a nearly straight leg cannot reach further down.
            self.pin.framesForwardKinematics(self.pin_model, self.ref_data, q)
            h = np.array([self._sole_min(self.ref_data, fid) for fid in self.foot_ids])
            dz = -float(np.max(h[h < h.min() + refmod.PLANT_HEIGHT]))
            q[2] += dz
            self.z_offset += dz
            q = refmod.plant_feet(self.pin_model, self.ref_data, q)
        qpos = sim.pin_to_mj_q(q)
        d = self.mj_data
        self.mujoco.mj_resetData(self.mj_model, d)
        d.qpos[:] = qpos
        self.mujoco.mj_forward(self.mj_model, d)
        self.frame = -1
        self.prev_ref = None
        self.offset_xy = None
        self.last_offset = np.zeros(2)  # m, the offset before the last re-anchoring
        self.swing_cmd = [None, None]
        self.tau_ff = np.zeros(29)
        self.plan = None
        self.fallen = False
        self.schedule.reset()
        self.yaw_offset = 0.0  # rad, heading added to every reference frame (re-anchoring at landings)
        self.hold_info = None  # the last reference frame with a foot in contact (the takeoff stance)
        self.in_flight = False
        self.penetration_dz = 0.0  # m, current raise of the reference out of the floor
        self.applied_dpsi = 0.0
        self.pivot_request = None  # (heading error rad, stance centre (2,)) from the last QP tick
        self.blend = None  # (held joint targets (29,), frames since landing) during a landing transition
        self.future = None  # preview of the reference (see set_preview)
        self.released = np.zeros(2, bool)  # feet let go by the capturability test, until the reference lands them
        self.jump = None  # flight="jump": the jump in progress (see _jump_phase)
        self.jumps = []  # flight="jump": the reference's flights, from the preview
        self.anchor_pending = False  # a touchdown asks to re-anchor the reference at the next frame
        return self._state(0.0, 0, np.ones(2, bool))

    def set_preview(self, frames) -> None:
        """Give the tracker the whole reference ahead of time (optional; call after ``reset``).

        With it a foot the reference lifts may leave the floor as soon as the step is
        capturable (:meth:`_capturable_step`), instead of only once the capture point is
        inside the remaining foot. ``frames``: (T, 36) the same frames later passed to
        :meth:`step`, one per 50 Hz frame, frame 0 first.
        """
        saved = self.prev_ref
        self.prev_ref = None
        contact, corners, sole, com, ang, raw = [], [], [], [], [], []
        try:
            for f in frames:
                qpos = self._frame_qpos(f)
                qpos[2] += self.z_offset
                info = self._reference_info(sim.mj_to_pin_q(qpos))
                self.prev_ref = info
                contact.append(info["contact"])
                corners.append([(M.rotation @ sim.SOLE_POINTS.T).T + M.translation for M in info["feet"]])
                sole.append(info["sole"])
                com.append(info["com"])
                raw.append(qpos)
                if self.flight == "jump":
                    ang.append(self.pin.computeCentroidalMomentum(self.pin_model, self.ref_data, info["q"], info["v"]).angular.copy())
        finally:
            self.prev_ref = saved
        self.future = {"contact": np.array(contact, bool), "corners": np.array(corners), "sole": np.array(sole),
                       "com": np.array(com), "frames": np.array(raw)}
        self.jumps = self._preview_jumps(np.array(ang)) if self.flight == "jump" else []

    def _preview_jumps(self, ang: np.ndarray) -> list[dict]:
        """The reference's flights that land, from the preview, with their ballistic takeoff.

        Each: ``air`` first frame with both soles off the floor, ``td`` first frame after it
        with a sole down again, ``land`` frame on which the schedule ends the flight; ``v0``
        (3,) m/s the takeoff CoM velocity of the ballistic arc from the reference CoM at
        ``air`` to the one at ``td`` (retargeted flights are not ballistic themselves; this
        is the momentum the robot must leave with to cover them); ``L0`` (3,) N m s the
        reference's mean centroidal angular momentum over the flight. Reference (not yet
        re-anchored) frame.
        """
        fut = self.future
        up = np.all(fut["sole"] >= REF_CONTACT_HEIGHT, axis=1)
        sched = FlightSchedule()
        jumps, start = [], None
        for t in range(len(up)):
            was = sched.in_flight
            in_flight, landed = sched.update(fut["contact"][t], airborne=fut["sole"][t] >= REF_CONTACT_HEIGHT)
            if in_flight and not was:
                start = t
            if landed and start is not None:
                air = start
                while air > 0 and up[air - 1]:
                    air -= 1
                td = air + 1
                while td < t and up[td]:
                    td += 1
                T = (td - air) * self.dt_frame
                dc = fut["com"][td] - fut["com"][air]
                v0 = dc / T
                v0[2] += 0.5 * GRAVITY * T
                # What the G1 can push off with: pushing the CoM sideways with the feet planted
                # also pitches the body (asap_jump_forward_level5 took off at 1 m/s with
                # -2.3 N m s of pitch momentum and landed on its face).
                vxy = np.linalg.norm(v0[:2])
                cap = MAX_TAKEOFF_VXY_LEVEL if self.level_takeoff else MAX_TAKEOFF_VXY
                if vxy > cap:
                    v0[:2] *= cap / vxy
                v0[2] = min(v0[2], MAX_TAKEOFF_VZ)
                L0 = ang[air:td].mean(axis=0) if len(ang) else np.zeros(3)
                stance = air - 1
                while stance > 0 and not fut["contact"][stance].any():
                    stance -= 1
                jumps.append({"air": air, "td": td, "land": t, "v0": v0, "L0": L0, "stance": max(stance, 0)})
            if not in_flight:
                start = None if not sched.in_flight else start
        return jumps

    def step(self, ref_frame) -> TrackerState:
        """Track one 50 Hz reference frame (10 physics steps).

        Args:
            ref_frame: (36,) root_pos, root_quat_wxyz, joint_pos, or a dict with those keys.
        """
        qpos_ref = self._frame_qpos(ref_frame)
        qpos_ref[2] += self.z_offset
        psi_before = self.yaw_offset
        if self.pivot_request is not None:
            self._follow_pivot(*self.pivot_request)
            self.pivot_request = None
        self.applied_dpsi = wrap(self.yaw_offset - psi_before)
        self._dz_before_frame = self.penetration_dz
        if self.anchor_pending:
            self._anchor_after_touchdown(qpos_ref)
        info = self._reference_info(sim.mj_to_pin_q(rotate_frame_z(qpos_ref, self.yaw_offset)), lift_penetration=True)
        prev = self.prev_ref or info
        self.prev_ref = info
        self.in_flight = False
        if self.flight_hold:
            info, prev = self._flight_phase(qpos_ref, info, prev)
        self.frame += 1
        m, d = self.mj_model, self.mj_data
        sat = 0
        fails = 0
        contact = np.ones(2, bool)
        for s in range(PHYSICS_PER_FRAME):
            q = sim.mj_to_pin_q(d.qpos)
            v = sim.mj_to_pin_v(d.qpos, d.qvel)
            if s % self.qp_every == 0:
                u = (s + self.qp_every) / PHYSICS_PER_FRAME
                target, contact = self._target(q, v, prev, info, u)
                a, tau, _, ok = self.qp.solve(q, v, target)
                if not ok:
                    fails += 1
                    a = np.zeros(35)
                    a[6:] = self.qp.gains.kp_post * (target.q[7:] - q[7:]) - self.qp.gains.kd_post * v[6:]
                    tau = self.tau_ff
                self.tau_ff = tau
                self.plan = (q[7:].copy(), v[6:].copy(), a[6:].copy(), s)
            q0, v0, a0, s0 = self.plan
            t = (s - s0) * sim.PHYSICS_DT
            q_des = q0 + v0 * t + 0.5 * a0 * t * t
            v_des = v0 + a0 * t
            kp, kd = self.kp, self.kd
            if self.soft_landing and self.jump is not None and (
                    self.jump["phase"] == "air" or (self.jump["phase"] == "land" and self.jump["land_frames"] < SOFT_FRAMES)):
                # Compliant legs through the touchdown: the impact's joint-velocity jump times
                # the stiff PD (10 Hz, zeta 2) asked for more than the motors give (torque
                # clipped at the touchdown frame); the QP's torques carry the landing.
                kp, kd = kp * self.leg_soft, kd * self.leg_soft
            tau = self.tau_ff + kp * (q_des - q[7:]) + kd * (v_des - v[6:])
            sat += int(np.sum(np.abs(tau) >= self.tau_lim))
            d.ctrl[:] = np.clip(tau, -self.tau_lim, self.tau_lim)
            self.mujoco.mj_step(m, d)
        self.fallen = self.fallen or d.qpos[2] < FALL_HEIGHT or not np.all(np.isfinite(d.qpos))
        if self.jump is not None and self.jump["phase"] == "land":
            self.jump["land_frames"] += 1
            if self.jump["land_frames"] >= LAND_FRAMES and self.frame >= self.jump["j"]["land"]:
                self.jump = None
        return self._state(sat / (PHYSICS_PER_FRAME * 29), fails, contact)

    # -- internals -----------------------------------------------------------
    def _follow_pivot(self, yaw_err: float, center: np.ndarray) -> None:
        """Turn the reference heading by ``yaw_err`` (rad) about ``center`` (m, world xy).

        For the pivot options (both off by default). A reference that pivots on a standing
        foot (asap_CR7_level2 spins on its right foot before its jump) turns a foot the robot
        keeps flat on the floor: the pelvis target twisted the robot's hip yaw to 1.8 rad and
        its pelvis 0.6-1.3 rad off, and it fell after landing. ``pivot_cancel`` undoes the
        reference's own stance-foot turn (rescues asap_CR7_level2, loses asap_shoot_level3);
        ``pivot_follow`` turns it toward the robot's stance feet at up to PIVOT_RATE.
        """
        dpsi = float(np.clip(yaw_err, -PIVOT_RATE * self.dt_frame, PIVOT_RATE * self.dt_frame)) if self.pivot_follow else float(yaw_err)
        if abs(dpsi) < 1e-12:
            return
        self.yaw_offset = wrap(self.yaw_offset + dpsi)
        c, s = np.cos(dpsi), np.sin(dpsi)
        Rz = np.array([[c, -s], [s, c]])
        # p' = Rz(psi) p + off turned about center: off' = Rz(dpsi) (off - center) + center.
        self.offset_xy = Rz @ (self.offset_xy - center) + center

    def _flight_phase(self, qpos_ref, info, prev):
        """Reference info to track this frame, given the flight schedule.

        In a reference flight phase the robot keeps the last reference frame that had a
        foot in contact (its takeoff stance), standing on both feet, at rest: it does not
        jump. When the reference lands, the reference is re-anchored on the robot: its
        heading is turned by the difference between the robot's feet and the reference's
        landing feet, and the xy offset snaps to the landing stance, so that the rest of
        the clip continues from where and how the robot actually stands.
        """
        in_flight, landed = self.schedule.update(info["contact"], airborne=info["sole"] >= REF_CONTACT_HEIGHT)
        if landed:
            pin, m, d = self.pin, self.pin_model, self.qp.data
            pin.framesForwardKinematics(m, d, sim.mj_to_pin_q(self.mj_data.qpos))
            act = mean_yaw([yaw_of(d.oMf[fid].rotation) for fid in self.foot_ids])
            ref = mean_yaw([yaw_of(f.rotation) for f in info["feet"]])
            self.yaw_offset = wrap(self.yaw_offset + act - ref)
            self.prev_ref = None  # no velocity from the heading change itself
            self.penetration_dz = self._dz_before_frame  # this frame's raise is stepped once
            info = self._reference_info(sim.mj_to_pin_q(rotate_frame_z(qpos_ref, self.yaw_offset)), lift_penetration=True)
            self.prev_ref = info
            prev = info
            self.offset_xy = None
        if landed and self.hold_info is not None and self.landing_blend:
            self.blend = (self.hold_info["q"][7:].copy(), 0)
        if self.flight == "jump":
            jumped = self._jump_phase(info, prev)
            if jumped is not None:
                if info["contact"].any() and not in_flight:
                    self.hold_info = info
                return jumped
        if in_flight and self.hold_info is not None:
            self.in_flight = True
            h = self.hold_info
            held = {**h, "v": np.zeros(35), "vcom": np.zeros(3), "vfeet": np.zeros((2, 3)), "contact": np.ones(2, bool)}
            return held, held
        if info["contact"].any():
            self.hold_info = info
        if self.blend is not None:
            # Landing transition (option, off): the joint targets move from the held takeoff
            # pose to the reference over LANDING_BLEND_FRAMES. Switching at once asks for up to
            # 1.9 rad joint steps at touchdown on asap_CR7_level2; blending did not save it.
            q_hold, k = self.blend
            w0 = _smoothstep(k / LANDING_BLEND_FRAMES)
            w1 = _smoothstep((k + 1) / LANDING_BLEND_FRAMES)
            prev = {**prev, "q": prev["q"].copy()}
            info = {**info, "q": info["q"].copy(), "v": info["v"] * w1}
            prev["q"][7:] = q_hold + w0 * (prev["q"][7:] - q_hold)
            info["q"][7:] = q_hold + w1 * (info["q"][7:] - q_hold)
            self.blend = None if k + 1 >= LANDING_BLEND_FRAMES else (q_hold, k + 1)
        return info, prev

    # -- jumps (flight="jump") ---------------------------------------------
    def _jump_phase(self, info, prev):
        """Reference info of this frame for a jump, or None where the v4 schedule decides.

        Phases of ``self.jump``: ``push`` (PUSH_FRAMES before the reference takeoff; the CoM
        law is :meth:`_push_law`), ``air`` (feet released at the takeoff if the CoM rises at
        TAKEOFF_MIN_VZ or more, until a foot touches the floor: :meth:`_air_target`), ``land``
        (LAND_FRAMES of :meth:`_land_law`; the reference's landing frame is held until the
        reference lands too).
        """
        t = self.frame + 1
        if self.jump is None:
            for j in self.jumps:
                if j["air"] - PUSH_FRAMES <= t < j["air"]:
                    self.jump = {"j": j, "phase": "push", "left": False, "since": t, "land_frames": 0}
                    break
        if self.jump is None:
            return None
        J = self.jump
        j = J["j"]
        if J["phase"] == "push" and t >= j["air"]:
            vz = self._com_state()[1][2]
            if vz < TAKEOFF_MIN_VZ:
                self.jump = None  # not rising: hold through the flight as "hold" does
                return None
            J.update(phase="air", since=t)
        if J["phase"] == "air":
            if t < j["land"] and (self.land_on_takeoff or self._com_state()[1][2] < 0.0):
                held = self._landing_info(j)  # falling: legs prepare the landing pose
                return held, held
            return info, prev
        if J["phase"] == "land" and t < j["land"]:
            held = self._landing_info(j)
            return held, held
        return info, prev

    def _com_state(self):
        """Actual CoM position and velocity (3,), (3,) from the MuJoCo state."""
        q = sim.mj_to_pin_q(self.mj_data.qpos)
        v = sim.mj_to_pin_v(self.mj_data.qpos, self.mj_data.qvel)
        c = self.pin.centerOfMass(self.pin_model, self.qp.data, q, v).copy()
        return c, self.qp.data.vcom[0].copy()

    def _landing_pose(self, j) -> int:
        """Reference frame the robot flies and lands in: its takeoff stance (v6) or the reference's landing (v5)."""
        return j["stance"] if self.land_on_takeoff else j["land"]

    def _landing_info(self, j) -> dict:
        """The landing pose (re-anchored like every frame), at rest, both feet in stance.

        v6 (``land_on_takeoff``): the reference's last frame with a foot down before the
        flight, the stance v4 holds through the flight; the robot flies with its legs in it
        (feet flat, placed relative to the CoM) and lands back into it, so the pose it lands
        in is one it stood in a moment before. v5: the reference's landing frame, which the
        robot, with a shorter flight than the reference's, reached tilted and mid-motion.
        """
        saved = self.prev_ref
        self.prev_ref = None
        try:
            info = self._reference_info(sim.mj_to_pin_q(rotate_frame_z(self.future["frames"][self._landing_pose(j)], self.yaw_offset)))
        finally:
            self.prev_ref = saved
        info["contact"] = np.ones(2, bool)
        return info

    def _anchor_after_touchdown(self, qpos_ref) -> None:
        """Re-anchor the reference on the robot's landed feet (heading and position), as at a v4 landing.

        Against the reference's landing frame while the reference is still in the air, else
        against this frame.
        """
        self.anchor_pending = False
        j = self.jump["j"] if self.jump is not None else None
        qpos = self.future["frames"][self._landing_pose(j)] if (j is not None and self.frame + 1 < j["land"]) else qpos_ref
        pin, m, d = self.pin, self.pin_model, self.qp.data
        pin.framesForwardKinematics(m, d, sim.mj_to_pin_q(self.mj_data.qpos))
        act = mean_yaw([yaw_of(d.oMf[fid].rotation) for fid in self.foot_ids])
        saved = self.prev_ref
        self.prev_ref = None
        ref = mean_yaw([yaw_of(f.rotation) for f in self._reference_info(sim.mj_to_pin_q(rotate_frame_z(qpos, self.yaw_offset)))["feet"]])
        self.prev_ref = saved
        self.yaw_offset = wrap(self.yaw_offset + act - ref)
        self.prev_ref = None  # no velocity from the heading change itself
        self.offset_xy = None

    def _turn(self, x: np.ndarray) -> np.ndarray:
        """A vector (3,) of the reference turned by the heading offset (re-anchoring)."""
        c, s = np.cos(self.yaw_offset), np.sin(self.yaw_offset)
        return np.array([c * x[0] - s * x[1], s * x[0] + c * x[1], x[2]])

    def _push_law(self, q, v, u):
        """Takeoff push: CoM acceleration (3,) m/s^2 and angular-momentum rate (3,) N m.

        The desired CoM velocity blends over the PUSH_FRAMES from the reference's (backward
        difference, so no flight frame leaks in) to the ballistic takeoff velocity ``v0`` at
        the reference takeoff; the angular momentum ramps to the reference's flight momentum
        ``L0``.
        Friction, unilateral contact and torque limits stay hard rows of the QP: what they do
        not allow is simply not realised.
        """
        j = self.jump["j"]
        t0 = j["air"] - PUSH_FRAMES
        t = self.frame + u

        com = self.future["com"]

        def v_des(tt):
            s = float(np.clip((tt - t0) / PUSH_FRAMES, 0.0, 1.0))
            k = int(np.clip(round(tt), 1, j["air"] - 1))
            v_ref = self._turn(com[k] - com[k - 1]) / self.dt_frame
            return (1.0 - s) * v_ref + s * self._turn(j["v0"]), s

        vd, s = v_des(t)
        vd1, _ = v_des(t + 1)
        pin, m, d = self.pin, self.pin_model, self.qp.data
        pin.centerOfMass(m, d, q, v)
        ddc = (vd1 - vd) / self.dt_frame + K_PUSH * (vd - d.vcom[0])
        L = pin.computeCentroidalMomentum(m, d, q, v).angular
        # Only the spin about the vertical is taken from the reference: roll/pitch momentum
        # makes the body tumble in the air and land tilted; the robot leaves with none.
        L_des = np.array([0.0, 0.0, s * j["L0"][2]])
        dL = K_MOMENTUM * (L_des - L)
        return ddc, dL

    def _foot_forces(self) -> np.ndarray:
        """Normal contact force (2,) N on the left/right foot from MuJoCo's contacts."""
        mj, m, d = self.mujoco, self.mj_model, self.mj_data
        if not hasattr(self, "_foot_bodies"):
            self._foot_bodies = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, n) for n in sim.FOOT_FRAMES]
        out = np.zeros(2)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            for k, b in enumerate(self._foot_bodies):
                if b in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
                    mj.mj_contactForce(m, d, i, f6)
                    out[k] += abs(f6[0])  # the contact frame's first axis is the normal
        return out

    def _land_law(self, q, v, com_t, pts, active) -> np.ndarray:
        """Landing impedance: CoM acceleration (3,) m/s^2.

        Height: PD to the reference landing height with damping ratio ~2 (KP_LAND, KD_LAND)
        instead of the stiff, lightly weighted PD of standing; horizontal: the capture point
        is brought to rest over the support (capture-point law with zero target velocity).
        """
        pin, m, d = self.pin, self.pin_model, self.qp.data
        c = pin.centerOfMass(m, d, q, v).copy()
        dc = d.vcom[0].copy()
        ddc = np.zeros(3)
        ddc[:2] = self._dcm_law(q, v, com_t, np.zeros(3), pts, active)
        z_t = com_t[2]
        if self.land_on_takeoff and "z_td" in self.jump:
            # CoM height allowance: the landing sinks at most LAND_SINK below the touchdown
            # height. The takeoff stance of a big jump is the bottom of its crouch
            # (asap_jump_forward_level5: the pelvis sank to the fall line after the landing).
            z_t = max(z_t, self.jump["z_td"] - LAND_SINK)
        ddc[2] = KP_LAND * (z_t - c[2]) - KD_LAND * dc[2]
        return ddc

    def _air_target(self, q, v, info, act_feet, low):
        """QP targets in the robot's flight: no contact, feet placed relative to the CoM.

        The reference's feet, pelvis and torso are taken relative to the reference CoM and
        heading and put on the robot's CoM and heading (its heading in the air is set by its
        angular momentum, not by the reference's). A touchdown (a foot on the floor after
        both left it, or feet that never left within LEAVE_TIMEOUT frames) ends the flight.
        """
        pin, m, d = self.pin, self.pin_model, self.qp.data
        J = self.jump
        on_ground = low < ACT_CONTACT_HEIGHT
        if self.land_on_takeoff and J["left"] and not on_ground.any():
            # Touchdown from the contact forces too: a foot that lands on an edge or a
            # corner may already carry the body while its lowest sole point reads above
            # ACT_CONTACT_HEIGHT for a few ms.
            on_ground = self._foot_forces() > TOUCHDOWN_FORCE
        if not on_ground.any():
            J["left"] = True
        if (J["left"] and on_ground.any()) or (not J["left"] and self.frame - J["since"] >= LEAVE_TIMEOUT):
            J.update(phase="land", land_frames=0, z_td=float(pin.centerOfMass(m, d, q, v)[2]))
            self.anchor_pending = True
            self.offset_xy = None
            self.swing_cmd = [None, None]
            return None
        c = pin.centerOfMass(m, d, q, v).copy()
        dc = d.vcom[0].copy()
        R_pelvis = d.oMf[self.qp.pelvis_id].rotation
        R_ref = pin.Quaternion(info["q"][3:7]).normalized().toRotationMatrix()
        dpsi = wrap(yaw_of(R_pelvis) - yaw_of(R_ref))
        Rz = pin.rpy.rpyToMatrix(0.0, 0.0, dpsi)
        foot_pos = np.array([c + Rz @ (f.translation - info["com"]) for f in info["feet"]])
        if self.land_on_takeoff:
            # Feet centred under the CoM (their spread and heights relative to the CoM kept):
            # the takeoff stance's CoM is already moving off its feet (asap_jump_degree_level2
            # landed with the CoM 10 cm beside both feet and toppled sideways).
            mid = np.mean([f.translation for f in info["feet"]], axis=0)
            foot_pos[:, :2] = c[:2] + np.array([(Rz @ (f.translation - mid))[:2] for f in info["feet"]])
            # Both feet at the lower one's height: a one-leg takeoff's stance frame has the
            # other foot up (asap_Kobe_level1 landed on one foot and held the other up).
            foot_pos[:, 2] = foot_pos[:, 2].min()
            if dc[2] > 0.0:
                # Rising: the feet are pulled up by TUCK_HEIGHT so both clear the floor (a toe
                # left on the floor read as a touchdown after LEAVE_TIMEOUT: asap_jump_degree_level4
                # rose at 0.8 m/s and was never airborne).
                foot_pos[:, 2] += TUCK_HEIGHT
        if dc[2] < 0.0:
            # Falling: the feet go under the capture point of the landing, c + c_dot / omega,
            # so that the robot lands with its horizontal momentum capturable by the stance.
            omega = np.sqrt(GRAVITY / max(info["com"][2] - min(f.translation[2] for f in info["feet"]), 0.3))
            foot_pos[:, :2] += dc[:2] / omega * LANDING_CAPTURE
        foot_rot = np.array([Rz @ f.rotation for f in info["feet"]])
        for k in range(2):
            if info["contact"][k]:
                foot_rot[k] = pin.rpy.rpyToMatrix(0.0, 0.0, yaw_of(foot_rot[k]))
        none = np.zeros(2, bool)
        return Target(
            q=info["q"], v=info["v"], com=c, vcom=dc,
            pelvis_rot=Rz @ R_ref, torso_rot=Rz @ _limit_lean(info["torso_rot"], MAX_TORSO_LEAN),
            foot_pos=foot_pos, foot_rot=foot_rot, foot_vel=np.array([dc, dc]),
            contact=none, points=np.zeros(8, bool),
        ), none

    # -- helpers -----------------------------------------------------------
    @staticmethod
    def _frame_qpos(frame) -> np.ndarray:
        if isinstance(frame, dict):
            qpos = np.concatenate([frame["root_pos"], frame["root_quat_wxyz"], frame["joint_pos"]]).astype(np.float64)
        else:
            qpos = np.array(frame, dtype=np.float64).reshape(-1)
        if qpos.shape != (36,) or not np.all(np.isfinite(qpos)):
            from flowguard.errors import InputValidationError

            raise InputValidationError(f"a reference frame must be 36 finite numbers (root 3, quat wxyz 4, joints 29); got {qpos.shape}")
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        return qpos

    def _ref_sole_min(self, q) -> float:
        self.pin.framesForwardKinematics(self.pin_model, self.ref_data, q)
        return float(min(self._sole_min(self.ref_data, fid) for fid in self.foot_ids))

    @staticmethod
    def _sole_min(data, fid) -> float:
        M = data.oMf[fid]
        return float(np.min((M.rotation @ sim.SOLE_POINTS.T)[2] + M.translation[2]))

    def _reference_info(self, q_ref, lift_penetration: bool = False) -> dict:
        pin, m, d = self.pin, self.pin_model, self.ref_data
        q_ref = refmod.flatten_feet(m, d, q_ref)
        pin.framesForwardKinematics(m, d, q_ref)
        com = pin.centerOfMass(m, d, q_ref).copy()
        feet = [d.oMf[fid].copy() for fid in self.foot_ids]
        torso_rot = d.oMf[self.qp.torso_id].rotation.copy()
        sole = np.array([self._sole_min(d, fid) for fid in self.foot_ids])
        if lift_penetration and self.lift_penetration:
            # Option (off): retargeted landings and crouches push the standing feet up to 8 cm
            # into the floor (asap_CR7_level2, asap_jump_degree): raise the whole frame until its
            # lowest standing foot is on the floor, so CoM and pelvis targets agree with feet
            # the robot keeps on the floor. Rate-limited; held while no foot is low. It changed
            # no outcome on the clips tried.
            low = sole < REF_CONTACT_HEIGHT
            want = max(0.0, -float(sole[low].min())) if low.any() else self.penetration_dz
            step = np.clip(want - self.penetration_dz, -PENETRATION_RATE * self.dt_frame, PENETRATION_RATE * self.dt_frame)
            self.penetration_dz += float(step)
            if self.penetration_dz > 0.0:
                dz = self.penetration_dz
                q_ref = q_ref.copy()
                q_ref[2] += dz
                com[2] += dz
                for f in feet:
                    f.translation = f.translation + np.array([0.0, 0.0, dz])
                sole = sole + dz
        info = {"q": q_ref, "com": com, "feet": feet, "sole": sole, "torso_rot": torso_rot}
        prev = self.prev_ref
        if prev is None:
            info.update(v=np.zeros(35), vcom=np.zeros(3), vfeet=np.zeros((2, 3)))
        else:
            info["v"] = pin.difference(m, prev["q"], q_ref) / self.dt_frame
            info["vcom"] = (com - prev["com"]) / self.dt_frame
            info["vfeet"] = np.array([(f.translation - p.translation) / self.dt_frame for f, p in zip(feet, prev["feet"])])
        speed = np.linalg.norm(info["vfeet"], axis=1)
        info["contact"] = (sole < REF_CONTACT_HEIGHT) & (speed < REF_CONTACT_SPEED)
        return info

    def _target(self, q, v, prev, info, u):
        """Task targets for the QP: the reference shifted onto the robot's actual support.

        Contact logic: a foot is in contact when it touches the floor and the reference
        stands on it. A foot the reference lifts is *held* on the floor until the
        capture point (CoM + CoM velocity / omega) is inside the remaining support
        polygon, while the CoM target is already clamped into that polygon: the
        weight shifts first, then the foot lifts (retargeted clips often lift a foot
        with the G1's CoM still several cm outside the stance foot).
        """
        pin, m, d = self.pin, self.pin_model, self.qp.data
        pin.framesForwardKinematics(m, d, q)
        act_feet = [d.oMf[fid] for fid in self.foot_ids]
        pts = np.vstack([(f.rotation @ sim.SOLE_POINTS.T).T + f.translation for f in act_feet])  # (8, 3)
        touching = pts[:, 2] < POINT_CONTACT_HEIGHT
        low = np.array([pts[4 * k: 4 * k + 4, 2].min() for k in range(2)])
        if self.jump is not None and self.jump["phase"] == "air":
            air = self._air_target(q, v, info, act_feet, low)
            if air is not None:
                return air
            pin.framesForwardKinematics(m, d, q)  # _air_target ran the CoM terms on the same data
        on_ground = low < ACT_CONTACT_HEIGHT
        ref_c = info["contact"]
        stance = on_ground & ref_c
        if not stance.any():
            stance = on_ground.copy()
        # Feet the reference stands on that hover just above the floor are landing: they
        # count in the support polygon and are sent straight down, flat.
        landing = ref_c & ~on_ground & (low < LANDING_HEIGHT)
        sup_feet = stance | landing
        contact = stance.copy()
        self.released &= ~ref_c
        lifting = on_ground & ~stance & ~self.released
        if lifting.any() and sup_feet.any():
            com_act = pin.centerOfMass(m, d, q, v)
            vcom = d.vcom[0]
            omega = np.sqrt(9.81 / max(com_act[2] - pts[:, 2].min(), 0.3))
            cp = com_act[:2] + vcom[:2] / omega
            poly = pts[np.repeat(sup_feet, 4), :2]
            if not (_inside(cp, poly, LIFT_MARGIN) and _inside(com_act[:2], poly, LIFT_MARGIN)):
                if self.preview_steps and self._capturable_step(cp, omega, poly, lifting, act_feet):
                    self.released |= lifting
                else:
                    contact |= lifting
        # Reference-to-robot offset from the feet both stand on (a foot the reference has already
        # moved but the robot still holds down would drag the whole reference with it), rate
        # limited so that a change of the stance set does not make every target jump.
        basis = stance if stance.any() else contact
        if basis.any():
            act_c = np.mean([(f.rotation @ SOLE_CENTER + f.translation)[:2] for f, c in zip(act_feet, basis) if c], axis=0)
            ref_cc = np.mean([(f.rotation @ SOLE_CENTER + f.translation)[:2] for f, c in zip(info["feet"], basis) if c], axis=0)
            want = act_c - ref_cc
            if self.pivot_follow and self.offset_xy is not None:
                # Heading error of the stance feet, applied once per frame in step().
                yaw_err = wrap(mean_yaw([yaw_of(f.rotation) for f, c in zip(act_feet, basis) if c])
                               - mean_yaw([yaw_of(f.rotation) for f, c in zip(info["feet"], basis) if c]))
                self.pivot_request = (yaw_err, act_c.copy())
            elif self.pivot_cancel and self.offset_xy is not None and prev is not info:
                # The reference's own turn of its stance feet this frame (a pivot), undone
                # about the robot's stance centre once per frame in step().
                turn = wrap(mean_yaw([yaw_of(f.rotation) for f, c in zip(info["feet"], basis) if c])
                            - mean_yaw([yaw_of(f.rotation) for f, c in zip(prev["feet"], basis) if c])
                            - self.applied_dpsi)  # prev was turned by the heading offset before this frame's step
                if abs(turn) > PIVOT_MIN_RATE * self.dt_frame:
                    self.pivot_request = (-turn, act_c.copy())
            if self.offset_xy is None:
                self.offset_xy = want
            else:
                step = want - self.offset_xy
                cap = OFFSET_RATE * self.qp_every * sim.PHYSICS_DT
                self.offset_xy = self.offset_xy + step * min(1.0, cap / max(np.linalg.norm(step), 1e-12))
        # No foot on the floor (a foot bouncing off at touchdown): this tick's targets use the
        # last offset, and the offset stays unset so the first stance snaps it. Setting it to
        # zero made it crawl back at OFFSET_RATE after a landing, the CoM target 5-10 cm off.
        if self.offset_xy is not None:
            self.last_offset = self.offset_xy
        elif not (self.land_on_takeoff and self.flight == "jump"):
            self.offset_xy = np.zeros(2)  # v5 and v4 (where no foot leaves the floor before a fall)
        off = np.array([*(self.offset_xy if self.offset_xy is not None else self.last_offset), 0.0])
        q_t = info["q"].copy()
        q_t[7:] = prev["q"][7:] + u * (info["q"][7:] - prev["q"][7:])
        com = prev["com"] + u * (info["com"] - prev["com"]) + off
        # Deep squats: keep the pelvis above PELVIS_MIN_HEIGHT (the CoM target rises by the deficit).
        deficit = PELVIS_MIN_HEIGHT - float(prev["q"][2] + u * (info["q"][2] - prev["q"][2]))
        vcom_t = info["vcom"].copy()
        if deficit > 0.0:
            com[2] += deficit
            vcom_t[2] = max(vcom_t[2], 0.0)  # the clamped target does not descend
        hover = np.zeros(2, bool)
        if self.land_on_takeoff and self.flight == "jump":
            # A contact foot with no sole corner on the floor (a landing foot 6-15 mm up) may
            # carry no force, yet its contact row froze it there: after a one-foot touchdown
            # asap_jump_degree_level1 stood on one foot with the other hovering 8 mm up for
            # 20 frames while its capture point ran off. Such a foot is put down, straight
            # and flat, as long as the other foot bears the weight.
            hover = contact & ~touching.reshape(2, 4).any(axis=1)
            if self.jump is not None and self.jump["phase"] == "land":
                # Until the reference lands, a foot still in the air after the touchdown
                # lands where it is, too, instead of swinging toward the held stance
                # (asap_jump_degree_level5, spinning, stood 25 frames on one foot).
                hover |= ~touching.reshape(2, 4).any(axis=1) & (low < SWING_LAND_HEIGHT)
            if not (contact & ~hover).any():
                hover[:] = False
            contact = contact & ~hover
        active = touching & np.repeat(contact, 4)
        if contact.any() and not active.any():
            active = np.repeat(contact, 4)
        com_free = com[:2].copy()
        if sup_feet.any():
            com[:2] = _clamp_to_polygon(com[:2], pts[np.repeat(sup_feet, 4), :2], POLYGON_MARGIN)
        elif contact.any():
            com[:2] = _clamp_to_polygon(com[:2], pts[active, :2], POLYGON_MARGIN)
        if self.in_flight and self.hold_centred and sup_feet.any():
            # Option (off): hold through a reference flight centred over the feet rather than
            # at the takeoff frame's CoM, which is already moving off them (asap_CR7_level2
            # waits out its flight 2 cm behind its toes); it did not save asap_CR7_level2.
            com[:2] = pts[np.repeat(sup_feet, 4), :2].mean(axis=0)
        if np.linalg.norm(com[:2] - com_free) > 1e-9:
            # A clamped target sits still on the polygon's boundary: the reference's CoM
            # velocity (a step the robot has not taken yet) would put the capture-point
            # target outside the support again.
            vcom_t[:2] = 0.0
        com_acc = None
        w_com_z, dL, w_ang = None, None, None
        if contact.any():
            com_acc = self._dcm_law(q, v, com, vcom_t, pts, active)
            phase = self.jump["phase"] if self.jump is not None else None
            if phase == "push":
                # Take off once the legs stop accelerating the CoM (it rises at TAKEOFF_MIN_VZ
                # or more and is past its peak speed), even before the reference's takeoff:
                # an extended leg can push no further, holding the feet down would brake.
                pin.centerOfMass(m, d, q, v)
                vz = float(d.vcom[0][2])
                self.jump["vz_max"] = max(self.jump.get("vz_max", 0.0), vz)
                if vz >= TAKEOFF_MIN_VZ and vz < self.jump["vz_max"] - PEAK_DROP:
                    self.jump.update(phase="air", since=self.frame)
                    if self.land_on_takeoff:  # fly in the takeoff stance from this tick on
                        info = prev = self._landing_info(self.jump["j"])
                    return self._target(q, v, prev, info, u)
                balance_xy = com_acc
                com_acc, dL = self._push_law(q, v, u)
                w_com_z = self.qp.gains.w_com
                if self.level_takeoff:
                    # Roll/pitch momentum cannot be removed in the air (v5 took off with
                    # 1.5-2.2 N m s, weight 200, and tumbled 0.2-0.7 rad before landing).
                    w_ang = np.array([W_ANG_LEVEL, W_ANG_LEVEL, self.qp.gains.w_ang])
                    if self.hop_in_place:
                        # A vertical hop: the horizontal CoM keeps the standing capture-point
                        # law, so the robot leaves from over its feet and lands there. The
                        # robot's 0.1-0.2 s flights cannot carry the feet to where a
                        # horizontal takeoff puts the CoM (asap_jump_forward_level1 landed
                        # with the capture point 18 cm off its feet, flight 5 frames).
                        com_acc[:2] = balance_xy
            elif phase == "land" and (self.jump["land_frames"] < LAND_FRAMES or self.land_on_takeoff):
                # land_on_takeoff: the landing impedance holds until the reference lands too
                # (with the standing z weight, 100, the held crouch sank 15 cm after LAND_FRAMES).
                com_acc = self._land_law(q, v, com, pts, active)
                w_com_z = self.qp.gains.w_com
                # The angular momentum the robot lands with is damped out, not left to the
                # hip strategy (which otherwise turned it into a slow backward topple).
                dL = -K_MOMENTUM * pin.computeCentroidalMomentum(m, d, q, v).angular
            pin.framesForwardKinematics(m, d, q)
        foot_pos = np.array([f.translation + off for f in info["feet"]])
        foot_rot = np.array([f.rotation for f in info["feet"]])
        floor_z = -SOLE_CENTER[2] - 0.003  # foot-frame height of a flat foot pressed on the floor
        for k in range(2):
            if ref_c[k]:
                yaw = np.arctan2(foot_rot[k][1, 0], foot_rot[k][0, 0])
                foot_rot[k] = pin.rpy.rpyToMatrix(0.0, 0.0, yaw)
                foot_pos[k, 2] = floor_z
            foot_pos[k, 2] = max(foot_pos[k, 2], floor_z)
        foot_vel = info["vfeet"].copy()
        dt = self.qp_every * sim.PHYSICS_DT
        for k in range(2):
            if hover[k]:
                # Down at HOVER_SPEED onto a target just below the floor: a PD to the floor
                # alone took 10 frames for 8 mm while the capture point ran off the other foot.
                foot_pos[k] = np.array([*act_feet[k].translation[:2], floor_z - HOVER_PRESS])
                foot_rot[k] = pin.rpy.rpyToMatrix(0.0, 0.0, yaw_of(act_feet[k].rotation))
                foot_vel[k] = np.array([0.0, 0.0, -HOVER_SPEED])
            if contact[k] or hover[k]:
                self.swing_cmd[k] = None
                continue
            # A swing foot starts from where it is and moves toward the reference at most
            # SWING_SPEED: a foot released late must not be yanked to a reference far ahead.
            cmd = act_feet[k].translation.copy() if self.swing_cmd[k] is None else self.swing_cmd[k]
            step = foot_pos[k] - cmd
            n = np.linalg.norm(step)
            new_cmd = cmd + step * min(1.0, SWING_SPEED * dt / max(n, 1e-12))
            foot_vel[k] = (new_cmd - cmd) / dt
            self.swing_cmd[k] = new_cmd
            foot_pos[k] = new_cmd
        target = Target(
            q=q_t, v=info["v"], com=com, vcom=vcom_t,
            pelvis_rot=pin.Quaternion(info["q"][3:7]).normalized().toRotationMatrix(),
            torso_rot=_limit_lean(info["torso_rot"], MAX_TORSO_LEAN),
            foot_pos=foot_pos, foot_rot=foot_rot,
            foot_vel=foot_vel, contact=contact, points=active, com_acc=com_acc,
            w_com_z=w_com_z, dL=dL, w_ang=w_ang,
        )
        return target, contact

    def _capturable_step(self, cp, omega, poly, lifting, act_feet) -> bool:
        """Whether the foot the reference lifts may go now: the step is capturable.

        From the preview, the reference puts the lifting foot back down ``T`` s from now at
        a known place (rotated and shifted like every target). With the CoP held at the
        stance-foot point nearest the capture point ``xi``, the LIPM capture point at
        touchdown is ``p + (xi - p) exp(omega T)``; the foot may lift when that point is
        inside the support after touchdown (stance foot plus landing foot, LIFT_MARGIN
        inside); a landing place beyond SWING_SPEED x T is moved back within that reach.
        v3 let a foot lift only once the capture point was inside the stance foot, which a
        walking gait never satisfies (its capture point runs ahead of the stance foot):
        gmt_basic_walk never lifted a foot and fell forward over its held feet.
        """
        if self.future is None or int(lifting.sum()) != 1:
            return False
        k = int(np.argmax(lifting))
        t = self.frame
        ahead = self.future["contact"][t + 1: t + 1 + PREVIEW_FRAMES, k]
        if not ahead.any():
            return False
        frames = int(np.argmax(ahead)) + 1
        T = frames * self.dt_frame
        c, s = np.cos(self.yaw_offset), np.sin(self.yaw_offset)
        Rz = np.array([[c, -s], [s, c]])
        land = self.future["corners"][t + frames, k][:, :2] @ Rz.T + (self.offset_xy if self.offset_xy is not None else 0.0)
        here = (act_feet[k].rotation @ sim.SOLE_POINTS.T).T[:, :2].mean(axis=0) + act_feet[k].translation[:2]
        # The swing target moves toward the reference at SWING_SPEED: a landing place further
        # than that reaches is where the foot will actually be at touchdown.
        step = land.mean(axis=0) - here
        reach = SWING_SPEED * T + SWING_REACH_SLACK
        land = land - step * max(0.0, 1.0 - reach / max(np.linalg.norm(step), 1e-12))
        p = _clamp_to_polygon(cp, poly, 0.0)
        xi_T = p + (cp - p) * np.exp(omega * T)
        return _inside(xi_T, np.vstack([poly, land]), LIFT_MARGIN)

    def _dcm_law(self, q, v, com_t, vcom_t, pts, active) -> np.ndarray:
        """Horizontal CoM acceleration (2,) m/s^2 from a capture-point (DCM) law.

        ``xi = c + c_dot / omega`` is driven to the target's capture point by asking for
        the CoP ``p = xi + (K_DCM / omega) (xi - xi_t)``; ``p`` is clamped to the contact
        polygon grown by ``-COP_MARGIN`` (2 cm), and the CoM acceleration that CoP produces,
        ``omega^2 (c - p)``, is what the QP tracks. A PD on the CoM asks for CoPs far
        outside a 6 cm wide foot for a few cm of error; this law asks for at most 2 cm
        beyond the feet, which the QP (whose contact forces stay inside the polygon) can
        only meet by changing the centroidal angular momentum: a bounded hip strategy.
        With the CoP kept inside, a CoM that reached the edge of the foot could not be
        brought back (ablation: quasi-static clips 21/21 -> 20/21, see the tracker README).
        """
        pin, m, d = self.pin, self.pin_model, self.qp.data
        c = pin.centerOfMass(m, d, q, v).copy()
        dc = d.vcom[0].copy()
        omega = np.sqrt(9.81 / max(c[2] - pts[:, 2].min(), 0.3))
        xi = c[:2] + dc[:2] / omega
        xi_t = com_t[:2] + vcom_t[:2] / omega
        poly = pts[active, :2]
        xi_t = _clamp_to_polygon(xi_t, poly, POLYGON_MARGIN)
        p = xi + (K_DCM / omega) * (xi - xi_t)
        p = _clamp_to_polygon(p, poly, COP_MARGIN)
        return omega**2 * (c[:2] - p)

    def _state(self, sat, fails, contact) -> TrackerState:
        d = self.mj_data
        self.pin.framesForwardKinematics(self.pin_model, self.qp.data, sim.mj_to_pin_q(d.qpos))
        airborne = all(self._sole_min(self.qp.data, fid) > AIRBORNE_HEIGHT for fid in self.foot_ids)
        return TrackerState(
            q=d.qpos.copy(), qvel=d.qvel.copy(), frame=self.frame, fallen=bool(self.fallen),
            saturation=float(sat), qp_failures=int(fails), contact=contact.copy(), flight=bool(self.in_flight),
            airborne=bool(airborne),
        )


def _smoothstep(x: float) -> float:
    """0 at x <= 0, 1 at x >= 1, C1 in between (3 x^2 - 2 x^3)."""
    x = min(max(float(x), 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _limit_lean(R: np.ndarray, max_lean: float) -> np.ndarray:
    """Tilt a rotation (3, 3) back toward upright so its z axis is at most ``max_lean`` (rad) from vertical."""
    z = R[:, 2]
    lean = float(np.arccos(np.clip(z[2], -1.0, 1.0)))
    if lean <= max_lean:
        return R
    axis = np.cross(z, [0.0, 0.0, 1.0])
    n = np.linalg.norm(axis)
    if n < 1e-9:
        return R
    import pinocchio as pin

    return pin.exp3(axis / n * (lean - max_lean)) @ R


def _inside(p: np.ndarray, pts: np.ndarray, margin: float) -> bool:
    """Whether ``p`` (2,) lies inside the convex hull of ``pts`` (N, 2) by at least ``margin`` (m)."""
    try:
        eq = ConvexHull(pts).equations
    except Exception:  # noqa: BLE001 - degenerate support (edge or point): never "inside"
        return False
    return bool(np.all(eq[:, :2] @ p + eq[:, 2] + margin <= 0))


def _clamp_to_polygon(p: np.ndarray, pts: np.ndarray, margin: float) -> np.ndarray:
    """Project ``p`` (2,) into the convex hull of ``pts`` (N, 2) shrunk toward its centroid.

    The shrink moves every hull vertex ``margin`` (m) toward the centroid (a negative
    ``margin`` grows the hull: see COP_MARGIN).

    With fewer than three non-collinear points the support is a segment or a point
    and ``p`` is projected onto it.
    """
    try:
        hull = ConvexHull(pts)
        verts = pts[hull.vertices]
    except Exception:  # noqa: BLE001 - Qhull raises on degenerate (collinear/duplicate) input
        i, j = np.unravel_index(np.argmax(((pts[:, None] - pts[None]) ** 2).sum(-1)), (len(pts), len(pts)))
        a, b = pts[i], pts[j]
        t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
        return a + t * (b - a)
    eq = hull.equations  # n.x + c <= 0 inside, unit normals
    if np.all(eq[:, :2] @ p + eq[:, 2] + margin <= 0):
        return p
    # Shrink toward the centroid, then take the nearest point on the shrunk boundary.
    c = verts.mean(axis=0)
    scale = np.clip(1 - margin / np.maximum(np.linalg.norm(verts - c, axis=1), 1e-6), 0.1, 2.0)
    verts = c + (verts - c) * scale[:, None]
    best, bd = p, np.inf
    for i in range(len(verts)):
        a, b = verts[i], verts[(i + 1) % len(verts)]
        t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
        x = a + t * (b - a)
        dist = np.linalg.norm(p - x)
        if dist < bd:
            best, bd = x, dist
    return best


@dataclass(frozen=True)
class TrackResult:
    """Outcome of :func:`track`.

    Attributes:
        metrics: :class:`flowguard.evaluation.TrackingMetrics` over valid frames.
        executed: joint_pos (T_e, 29), root_pos (T_e, 3), root_quat_wxyz (T_e, 4) of the
            executed frames (the rollout stops at the fall frame).
        reference: the 50 fps, ground-aligned reference actually tracked (T frames).
        saturation: (T_e,) per-frame fraction of torque samples at the effort limit.
        contact: (T_e, 2) contact flags the controller used.
        flight: (T_e,) frames in a reference flight phase (the robot held its takeoff stance).
        airborne: (T_e,) frames that ended with both of the robot's feet off the floor.
        ref_airborne: (T_e,) frames of the reference with both soles >= REF_CONTACT_HEIGHT up.
        qp_failures: QP solves that did not converge.
        wall_s: wall-clock seconds of the rollout.
    """

    metrics: object
    executed: dict
    reference: dict
    saturation: np.ndarray
    contact: np.ndarray
    flight: np.ndarray
    qp_failures: int
    wall_s: float
    airborne: np.ndarray | None = None
    ref_airborne: np.ndarray | None = None

    @property
    def flight_frames(self) -> int:
        return int(np.sum(self.flight))

    @property
    def airborne_frames(self) -> int:
        return int(np.sum(self.airborne)) if self.airborne is not None else 0

    @property
    def ref_airborne_frames(self) -> int:
        return int(np.sum(self.ref_airborne)) if self.ref_airborne is not None else 0

    def flights_followed(self, slack: int = FOLLOW_SLACK) -> tuple[int, int]:
        """(reference flights the robot followed, reference flights) over the executed frames.

        A reference flight is a run of frames with both reference soles >= REF_CONTACT_HEIGHT
        up; the robot follows it when it is airborne (both feet > AIRBORNE_HEIGHT up) on at
        least one frame from ``slack`` frames before the run to ``slack`` frames after it.
        """
        if self.airborne is None or self.ref_airborne is None:
            return 0, 0
        ref, air = np.asarray(self.ref_airborne, bool), np.asarray(self.airborne, bool)
        followed = total = 0
        t = 0
        while t < len(ref):
            if not ref[t]:
                t += 1
                continue
            end = t
            while end < len(ref) and ref[end]:
                end += 1
            total += 1
            followed += bool(air[max(0, t - slack): end + slack].any())
            t = end
        return followed, total

    @property
    def success(self) -> bool:
        return self.metrics.success

    def summary(self) -> dict:
        """The JSON object of ``run --json``."""
        m = self.metrics
        return {
            "success": m.success, "fall_frame": m.fall_frame, "frames": m.frames,
            "e_mpjpe_mm": m.e_mpjpe_mm, "e_gmpjpe_mm": m.e_gmpjpe_mm, "e_dof_deg": m.e_dof_deg,
            "torque_saturation_rate": m.torque_saturation_rate, "qp_failures": self.qp_failures,
            "wall_s": round(self.wall_s, 2),
        }


def track(reference: dict, seconds: float | None = None, ground_align: bool = True,
          qp_every: int = 2, gains: Gains | None = None, **tracker_options) -> TrackResult:
    """Track a whole reference in closed loop and score it.

    Args:
        reference: joint_pos (T, 29) rad, root_pos (T, 3) m, root_quat_wxyz (T, 4), fps.
        seconds: track only the first ``seconds`` (None: all).
        ground_align: shift the clip so its feet touch the floor (see :func:`reference.ground_align`).
        qp_every: physics steps between QP solves.
        gains: controller gains.
        tracker_options: further :class:`Tracker` keyword arguments (ablations, e.g. ``flight_hold=False``).

    Returns:
        :class:`TrackResult`; the rollout stops at the first frame below 0.3 m.
    """
    import time

    from flowguard.evaluation import tracking_metrics

    ref = refmod.resample(reference)
    if seconds is not None:
        ref = {**ref, **{k: ref[k][: max(1, int(round(seconds * ref["fps"])))] for k in ("joint_pos", "root_pos", "root_quat_wxyz")}}
    if ground_align:
        ref = refmod.ground_align(ref)
    T = ref["joint_pos"].shape[0]
    frames = [np.concatenate([ref["root_pos"][t], ref["root_quat_wxyz"][t], ref["joint_pos"][t]]) for t in range(T)]
    t0 = time.perf_counter()
    tr = Tracker(qp_every=qp_every, gains=gains, **tracker_options)
    tr.reset(frames[0], ground_align=True)
    tr.set_preview(frames)
    ref["root_pos"] = ref["root_pos"] + np.array([0.0, 0.0, tr.z_offset])
    qs, sats, contacts, flights, airs, fails = [], [], [], [], [], 0
    for t in range(T):
        st = tr.step(frames[t])
        qs.append(st.q)
        sats.append(st.saturation)
        contacts.append(st.contact)
        flights.append(st.flight)
        airs.append(st.airborne)
        fails += st.qp_failures
        if st.fallen:
            break
    qs = np.array(qs)
    executed = {"joint_pos": qs[:, 7:], "root_pos": qs[:, :3], "root_quat_wxyz": qs[:, 3:7]}
    metrics = tracking_metrics(executed, ref, saturation=np.array(sats))
    ref_up = np.all(tr.future["sole"][: len(qs)] >= REF_CONTACT_HEIGHT, axis=1)
    return TrackResult(metrics, executed, ref, np.array(sats), np.array(contacts), np.array(flights, bool), fails,
                       time.perf_counter() - t0, np.array(airs, bool), ref_up)
