"""Stage 3 dynamic feasibility: balance, torque and ground contact of a reference with its root.

The kinematic screen (:mod:`flowguard.kinematic`) asks whether each joint can do what the
reference asks; these checks ask whether the whole floating-base robot can: whether the
contacts the reference implies can supply the centroidal wrench it needs (``balance``),
whether the joints can supply the torques (``torque``), and whether the feet touch the floor
the way feet do (``penetration``, ``float``, ``skate``). Definitions, thresholds and costs:
``docs/stage3-dynamics.md``.

Modules, one concern each:

* :mod:`.thresholds` -- :class:`DynamicsThresholds`, every number the checks use;
* :mod:`.trajectory` -- finite differences and one Pinocchio pass per frame
  (configuration, velocity, acceleration, CoM, centroidal angular momentum, sole points);
* :mod:`.contacts` -- the sole model of the feet and contacts inferred from height and speed;
* :mod:`.support` -- convex support polygon and signed distance to it;
* :mod:`.centroidal` -- required contact wrench, ZMP, unilateral and friction tests, flight;
* :mod:`.torque` -- wrench distribution QP (proxsuite) and floating-base inverse dynamics;
* :mod:`.ground` -- penetration, float and skate;
* :mod:`.plausibility` -- clip-level metrics for generator benchmarks;
* :mod:`.screen` -- :class:`DynamicScreen`, which runs the checks and feeds
  :class:`~flowguard.kinematic.KinematicScreen`.

Pinocchio and proxsuite are imported by the modules that need them, so importing this
package (for the check names) costs nothing.
"""

from __future__ import annotations

#: Names of the dynamic checks, as accepted in ``KinematicScreen(checks=...)``.
DYNAMIC_CHECKS = ("balance", "torque", "penetration", "float", "skate")
#: The cheap subset (no QP): what ``flowguard screen`` and the benchmark call "default".
DEFAULT_DYNAMIC_CHECKS = ("balance", "penetration", "float", "skate")

from .thresholds import DynamicsThresholds  # noqa: E402

__all__ = ["DYNAMIC_CHECKS", "DEFAULT_DYNAMIC_CHECKS", "DynamicsThresholds", "DynamicScreen", "CheckResult"]


def __getattr__(name):  # lazy: DynamicScreen pulls in Pinocchio
    if name in ("DynamicScreen", "CheckResult", "DynamicReport"):
        from . import screen

        return getattr(screen, name)
    raise AttributeError(name)
