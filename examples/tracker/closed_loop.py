"""The MuJoCo tracker behind flowguard's evaluation harness (``flowguard.eval.tracker.Tracker``).

    flowguard evaluate stage2 --tracker examples.tracker.closed_loop:MujocoTracker ...

:class:`MujocoTracker` runs exactly what :func:`examples.tracker.track` runs (resample to
50 fps, ground alignment, a fresh :class:`~examples.tracker.tracker.Tracker` per rollout,
stop at the first fallen frame), split into the harness's ``reset`` / ``step`` /
``result`` so that the harness drives the loop and scores the motion itself.
"""

from __future__ import annotations

import numpy as np

from flowguard.eval.tracker import TrackedMotion

from . import reference as refmod
from .controller import Gains
from .tracker import Tracker


class MujocoTracker:
    """Whole-body QP tracker of the G1 in MuJoCo, one reference frame per ``step``.

    Args:
        qp_every: physics steps (2 ms) between QP solves.
        ground_align: shift the reference so its feet touch the floor.
        gains: controller gains (:class:`~examples.tracker.controller.Gains` fields as a dict).
    """

    def __init__(self, qp_every: int = 2, ground_align: bool = True, gains: dict | None = None):
        self.qp_every = int(qp_every)
        self.ground_align = bool(ground_align)
        self.gains = Gains(**gains) if gains else None
        self._ref = None

    def make_tracker(self):
        """The streaming tracker of one rollout (``reset(q0, ground_align)`` / ``step(frame)``);
        :class:`.onnx_policy.OnnxHarnessTracker` puts an ONNX policy here."""
        return Tracker(qp_every=self.qp_every, gains=self.gains)

    def reset(self, reference) -> None:
        ref = refmod.resample(dict(reference))
        if self.ground_align:
            ref = refmod.ground_align(ref)
        self._frames = [np.concatenate([ref["root_pos"][t], ref["root_quat_wxyz"][t], ref["joint_pos"][t]])
                        for t in range(ref["joint_pos"].shape[0])]
        # A fresh controller per rollout: no warm start or filter state carries over.
        self._tracker = self.make_tracker()
        self._tracker.reset(self._frames[0], ground_align=True)
        if callable(getattr(self._tracker, "set_preview", None)):
            self._tracker.set_preview(self._frames)  # the harness knows the whole reference: give the preview
        ref["root_pos"] = ref["root_pos"] + np.array([0.0, 0.0, self._tracker.z_offset])
        self._ref = ref
        self._qs, self._sats = [], []

    def step(self) -> bool:
        t = len(self._qs)
        if self._ref is None or t >= len(self._frames):
            return False
        st = self._tracker.step(self._frames[t])
        self._qs.append(st.q)
        self._sats.append(st.saturation)
        return not st.fallen and t + 1 < len(self._frames)

    def result(self) -> TrackedMotion:
        qs = np.array(self._qs).reshape(-1, 36)
        executed = {"joint_pos": qs[:, 7:], "root_pos": qs[:, :3], "root_quat_wxyz": qs[:, 3:7]}
        reference = {k: self._ref[k] for k in ("joint_pos", "root_pos", "root_quat_wxyz")}
        return TrackedMotion(executed, reference, np.array(self._sats))
