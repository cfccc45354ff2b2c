"""Robot description for the kinematic screen: limits, nominal pose, collision models.

A :class:`RobotSpec` is the immutable description (loaded once, shared); per-call
scratch (Pinocchio ``Data``, Coal requests) lives in the screen that uses it, the
way Pinocchio splits ``Model`` from ``Data``.

Two constructors:

* :meth:`RobotSpec.g1` reads the numbers shipped inside the package
  (``flowguard/robots/g1/``, read with :mod:`importlib.resources`; generated from
  the URDF by the repository's ``python g1_limits/generate.py``).
* :meth:`RobotSpec.from_urdf` derives them from any URDF with the same code.

Pinocchio and Coal are imported inside the methods that need them, so reading the
limits alone costs only numpy and tomllib (``tomli`` on Python 3.10).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from flowguard.errors import RobotModelError, require

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser from PyPI (a dependency with a version marker)
    import tomli as tomllib

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

#: Environment variable that overrides the folder holding the G1 data files.
G1_LIMITS_ENV = "FLOWGUARD_G1_LIMITS"
#: Environment variable that overrides the G1 URDF path.
G1_URDF_ENV = "FLOWGUARD_G1_URDF"
#: URDF of the G1 inside example-robot-data's ``robots/`` folder.
G1_URDF_RELPATH = "g1_description/urdf/g1_29dof_rev_1_0.urdf"


def _readonly(a: Any, dtype=np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


def default_g1_limits_dir() -> "Path | Traversable":
    """Folder of the G1 data: ``$FLOWGUARD_G1_LIMITS`` or the package's ``flowguard/robots/g1``."""
    env = os.environ.get(G1_LIMITS_ENV)
    if env:
        return Path(env)
    from flowguard.robots import shipped_data

    return shipped_data("g1")


def example_robot_data_dir() -> Path:
    """The ``robots/`` folder of the installed PyPI ``example-robot-data`` (cmeel layout).

    Raises:
        RobotModelError: when the package is not installed.
    """
    suffix = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"
    roots = [Path(p) for p in sys.path if p] + [Path(sys.prefix) / "lib"]
    for root in roots:
        cand = root / suffix
        if cand.is_dir():
            return cand
    try:  # cmeel also ships a helper module when its site dir is on sys.path
        import example_robot_data  # type: ignore[import-not-found]

        return Path(example_robot_data.getModelPath(G1_URDF_RELPATH)) / "robots"
    except Exception as exc:  # noqa: BLE001 - any failure means "not found"
        raise RobotModelError(
            "example-robot-data is not installed (no cmeel.prefix/share/example-robot-data "
            "on sys.path); install the 'robot' extra: pip install 'flowguard[robot]', "
            f"or set {G1_URDF_ENV} to a G1 URDF"
        ) from exc


def default_g1_urdf() -> Path:
    """The G1 URDF: ``$FLOWGUARD_G1_URDF`` or the one in example-robot-data."""
    env = os.environ.get(G1_URDF_ENV)
    return Path(env) if env else example_robot_data_dir() / G1_URDF_RELPATH


def package_dirs_for(urdf_path: Path) -> tuple[Path, ...]:
    """Folders that ``package://`` mesh URIs of ``urdf_path`` resolve against.

    For example-robot-data the URIs read ``package://example-robot-data/robots/...``,
    so the package root is the ``share`` folder three levels above the URDF's robot.
    """
    dirs = []
    for parent in urdf_path.resolve().parents:
        if parent.name == "example-robot-data":
            dirs.append(parent.parent)
        dirs.append(parent)
        if len(dirs) > 6:
            break
    return tuple(dirs)


@dataclass(frozen=True, eq=False)
class SphereModel:
    """Spheres on links and the pairs to test (the paper's self-collision model).

    A pair ``(a, b)`` collides when ``|c_a - c_b| < r_a + r_b + margin``.

    Attributes:
        names: sphere names, ``(S,)``.
        links: URDF link each sphere rides on, ``(S,)``.
        offsets: centres in the link frames, ``(S, 3)`` m.
        radii: ``(S,)`` m.
        pairs: indices into ``names``, ``(P, 2)`` int.
        margin: safety margin added to ``r_a + r_b``, m.
    """

    names: tuple[str, ...]
    links: tuple[str, ...]
    offsets: np.ndarray
    radii: np.ndarray
    pairs: np.ndarray
    margin: float

    @property
    def pair_names(self) -> tuple[str, ...]:
        """``"a|b"`` per pair, ``(P,)``."""
        return tuple(f"{self.names[a]}|{self.names[b]}" for a, b in self.pairs)

    @property
    def thresholds(self) -> np.ndarray:
        """``r_a + r_b + margin`` per pair, ``(P,)`` m."""
        return self.radii[self.pairs[:, 0]] + self.radii[self.pairs[:, 1]] + self.margin

    @classmethod
    def from_toml(cls, path: "str | Path | Traversable") -> "SphereModel":
        """Read ``collision_spheres.toml`` (schema in ``g1_limits/README.md``).

        Raises:
            RobotModelError: missing file, unknown sphere in a pair, bad radius.
        """
        data = _load_toml(path)
        try:
            spheres = data["sphere"]
            names = tuple(str(s["name"]) for s in spheres)
            links = tuple(str(s["link"]) for s in spheres)
            offsets = np.array([s.get("offset", [0.0, 0.0, 0.0]) for s in spheres], float)
            radii = np.array([s["radius"] for s in spheres], float)
            index = {n: i for i, n in enumerate(names)}
            pairs = np.array([[index[p["a"]], index[p["b"]]] for p in data["pair"]], int)
            margin = float(data.get("margin", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise RobotModelError(f"{path}: malformed sphere model ({exc!r}); schemas in g1_limits/README.md") from exc
        if len(set(names)) != len(names) or offsets.shape != (len(names), 3) or (radii <= 0).any() or margin < 0:
            raise RobotModelError(f"{path}: sphere names must be unique, offsets (3,), radii > 0, margin >= 0")
        return cls(names, links, _readonly(offsets), _readonly(radii), _readonly(pairs, int), margin)


def _load_toml(path: "str | Path | Traversable") -> dict:
    """Parse a TOML file given as a path or a package resource (``Traversable``)."""
    if isinstance(path, str):
        path = Path(path)
    if not path.is_file():
        raise RobotModelError(
            f"robot data file {path} not found; regenerate with 'python g1_limits/generate.py' "
            f"or point {G1_LIMITS_ENV} at a folder holding it"
        )
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise RobotModelError(f"{path}: not valid TOML ({exc})") from exc


@dataclass(frozen=True, eq=False)
class RobotSpec:
    """Immutable limits and collision description of a floating-base robot.

    Arrays are read-only, shape ``(n,)`` in joint order of the URDF (Pinocchio's
    order, which is depth-first as written in the file).

    Attributes:
        name: robot name.
        joint_names: actuated joints, ``(n,)``.
        q_min, q_max: position limits, rad.
        v_max: velocity limits (symmetric), rad/s.
        a_max: acceleration limits (symmetric), rad/s^2 (derived, see g1_limits/README.md).
        effort_max: effort limits, N m.
        nominal_q: standing pose, rad.
        nominal_root_pos: pelvis position at the standing pose, ``(3,)`` m.
        nominal_root_quat_wxyz: pelvis orientation, ``(4,)`` scalar first.
        urdf_path: the URDF the numbers came from.
        spheres: sphere self-collision model, or None.
        allowed_pairs: link pairs (sorted names) never tested by the convex check.
        provenance: free-form notes (sources, derivation), from the data file.
    """

    name: str
    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    effort_max: np.ndarray
    nominal_q: np.ndarray
    nominal_root_pos: np.ndarray
    nominal_root_quat_wxyz: np.ndarray
    urdf_path: Path
    spheres: SphereModel | None = None
    allowed_pairs: frozenset = frozenset()
    provenance: Mapping[str, Any] = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        n = len(self.joint_names)
        for attr in ("q_min", "q_max", "v_max", "a_max", "effort_max", "nominal_q"):
            arr = getattr(self, attr)
            if np.shape(arr) != (n,) or not np.isfinite(arr).all():
                raise RobotModelError(f"RobotSpec.{attr} must be finite with shape ({n},), got {np.shape(arr)}")
            object.__setattr__(self, attr, _readonly(arr))
        if (self.q_min > self.q_max).any() or (self.v_max <= 0).any() or (self.a_max <= 0).any():
            raise RobotModelError("RobotSpec needs q_min <= q_max and positive v_max, a_max")
        object.__setattr__(self, "nominal_root_pos", _readonly(self.nominal_root_pos))
        object.__setattr__(self, "nominal_root_quat_wxyz", _readonly(self.nominal_root_quat_wxyz))
        object.__setattr__(self, "urdf_path", Path(self.urdf_path))

    @property
    def n_joints(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    # ---------------------------------------------------------------- constructors
    @classmethod
    def g1(cls, limits_dir: "str | Path | Traversable | None" = None,
           urdf_path: str | Path | None = None) -> "RobotSpec":
        """The Unitree G1 29-DoF from the data shipped in the package (``flowguard/robots/g1``).

        Args:
            limits_dir: folder with ``g1_29dof.toml``, ``collision_spheres.toml`` and
                ``allowed_collision_pairs.toml``; default ``$FLOWGUARD_G1_LIMITS`` or
                the package's own copy (works from a wheel).
            urdf_path: G1 URDF; default ``$FLOWGUARD_G1_URDF`` or example-robot-data's.
                Resolved lazily: the limits load without the URDF.

        Raises:
            RobotModelError: a data file is missing or malformed.
        """
        d = Path(limits_dir) if isinstance(limits_dir, str) else limits_dir
        if d is None:
            d = default_g1_limits_dir()
        data = _load_toml(d / "g1_29dof.toml")
        try:
            joints = data["joint"]
            names = tuple(j["name"] for j in joints)
            col = {k: np.array([j[k] for j in joints], float)
                   for k in ("lower", "upper", "velocity", "acceleration", "effort", "nominal")}
            root = data["nominal_root"]
            prov = dict(data.get("provenance", {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise RobotModelError(f"{d / 'g1_29dof.toml'}: malformed ({exc!r}); regenerate it") from exc
        urdf = Path(urdf_path) if urdf_path is not None else None
        spec = cls(
            name=str(data.get("robot", "g1_29dof")),
            joint_names=names,
            q_min=col["lower"], q_max=col["upper"], v_max=col["velocity"],
            a_max=col["acceleration"], effort_max=col["effort"], nominal_q=col["nominal"],
            nominal_root_pos=root["pos"], nominal_root_quat_wxyz=root["quat_wxyz"],
            urdf_path=urdf if urdf is not None else Path(G1_URDF_RELPATH),
            spheres=SphereModel.from_toml(d / "collision_spheres.toml"),
            allowed_pairs=load_allowed_pairs(d / "allowed_collision_pairs.toml"),
            provenance=prov,
        )
        if urdf is None:
            spec._cache["urdf_lazy"] = True  # resolved against example-robot-data on first use
        return spec

    @classmethod
    def from_urdf(
        cls,
        urdf_path: str | Path,
        *,
        nominal_q: Sequence[float] | Mapping[str, float] | None = None,
        armature: Sequence[float] | Mapping[str, float] | None = None,
        acceleration_limits: Sequence[float] | None = None,
        spheres: SphereModel | str | Path | None = None,
        allowed_pairs: Sequence[tuple[str, str]] | str | Path | None = None,
        name: str | None = None,
    ) -> "RobotSpec":
        """Derive a spec from any floating-base URDF with revolute/prismatic joints.

        Position, velocity and effort limits come from ``<limit>``. Acceleration
        limits, unless given, are ``effort_j * (M^-1)_jj`` at the nominal pose with
        ``armature`` on the diagonal (see :func:`derive_acceleration_limits`). The root height puts the lowest collision
        point at z = 0.

        Args:
            urdf_path: URDF file; meshes resolved against its ``package://`` root.
            nominal_q: standing pose ``(n,)`` or ``{joint: rad}`` (others 0, clipped
                into limits); default all zeros clipped into limits.
            armature: reflected rotor inertia ``(n,)`` or ``{joint: kg m^2}``.
            acceleration_limits: explicit ``(n,)`` rad/s^2, overriding the derivation.
            spheres: a :class:`SphereModel` or its TOML path.
            allowed_pairs: link pairs skipped by the convex check, or a TOML path;
                default: parent-child pairs (through links without geometry).
            name: robot name; default the URDF's.

        Raises:
            RobotModelError: the URDF cannot be parsed or a joint has no finite limits.
        """
        pin = require("pinocchio", "robot")
        urdf = Path(urdf_path)
        if not urdf.is_file():
            raise RobotModelError(f"URDF {urdf} not found")
        try:
            model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
        except Exception as exc:  # noqa: BLE001
            raise RobotModelError(f"Pinocchio cannot parse {urdf}: {exc}") from exc
        names = tuple(model.names[i] for i in range(2, model.njoints))
        if model.nq != 7 + len(names) or model.nv != 6 + len(names):
            raise RobotModelError(f"{urdf}: only 1-DoF joints (revolute/prismatic) are supported")
        lo, hi = model.lowerPositionLimit[7:].copy(), model.upperPositionLimit[7:].copy()
        vel, eff = model.velocityLimit[6:].copy(), model.effortLimit[6:].copy()
        bad = ~(np.isfinite(lo) & np.isfinite(hi) & (vel > 0) & (eff > 0) & (np.abs(lo) < 1e6) & (np.abs(hi) < 1e6))
        if bad.any():
            raise RobotModelError(f"{urdf}: joints {[names[i] for i in np.flatnonzero(bad)]} lack finite limits")
        q_nom = np.clip(_per_joint(nominal_q, names, 0.0, "nominal_q"), lo, hi)
        arm = _per_joint(armature, names, 0.0, "armature")
        if acceleration_limits is None:
            a_max = derive_acceleration_limits(model, q_nom, eff, arm)
        else:
            a_max = np.asarray(acceleration_limits, float)
        sph = SphereModel.from_toml(spheres) if isinstance(spheres, (str, Path)) else spheres
        if isinstance(allowed_pairs, (str, Path)):
            allowed = load_allowed_pairs(allowed_pairs)
        elif allowed_pairs is None:
            allowed = frozenset(adjacent_link_pairs(model, urdf))
        else:
            allowed = frozenset(tuple(sorted(p)) for p in allowed_pairs)
        z0 = nominal_root_height(model, urdf, q_nom)
        spec = cls(
            name=name or model.name, joint_names=names, q_min=lo, q_max=hi, v_max=vel, a_max=a_max,
            effort_max=eff, nominal_q=q_nom, nominal_root_pos=[0.0, 0.0, z0],
            nominal_root_quat_wxyz=[1.0, 0.0, 0.0, 0.0], urdf_path=urdf, spheres=sph,
            allowed_pairs=allowed,
            provenance={"source": str(urdf), "acceleration": "effort * diag(inv(M(nominal) + armature))"
                        if acceleration_limits is None else "given"},
        )
        spec._cache["model"] = model
        return spec

    # ---------------------------------------------------------------- pinocchio
    def resolved_urdf(self) -> Path:
        """The URDF path, resolving the G1 default lazily against example-robot-data."""
        if "urdf" not in self._cache:
            path = default_g1_urdf() if self._cache.get("urdf_lazy") else self.urdf_path
            if not path.is_file():
                raise RobotModelError(f"URDF {path} not found; pass urdf_path= or set {G1_URDF_ENV}")
            self._cache["urdf"] = path
        return self._cache["urdf"]

    def model(self):
        """Pinocchio model with a free-flyer root, built once and cached.

        Its configuration is ``[x, y, z, qx, qy, qz, qw, q_1..q_n]``: Pinocchio's
        quaternion is x, y, z, w while flowguard's data is w, x, y, z.
        """
        if "model" not in self._cache:
            pin = require("pinocchio", "robot")
            urdf = self.resolved_urdf()
            try:
                model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
            except Exception as exc:  # noqa: BLE001 - Pinocchio raises bare RuntimeError/ValueError
                raise RobotModelError(f"Pinocchio cannot parse {urdf}: {exc}") from exc
            names = tuple(model.names[i] for i in range(2, model.njoints))
            if names != self.joint_names:
                raise RobotModelError(
                    f"{urdf} joints {names[:3]}... do not match the spec's {self.joint_names[:3]}...; "
                    "regenerate the limits from this URDF"
                )
            self._cache["model"] = model
        return self._cache["model"]

    def full_configuration(self, joint_q: np.ndarray, root_pos=None, root_quat_wxyz=None) -> np.ndarray:
        """Pinocchio configuration ``(nq,)`` from joint angles ``(n,)`` and a root pose.

        The root defaults to the identity (self-collision does not depend on it).
        """
        q = np.zeros(7 + self.n_joints)
        q[6] = 1.0
        if root_pos is not None:
            q[:3] = root_pos
        if root_quat_wxyz is not None:
            w, x, y, z = root_quat_wxyz
            q[3:7] = (x, y, z, w)
        q[7:] = joint_q
        return q

    def fk(self, joint_q: np.ndarray, frames: Sequence[str], root_pos=None, root_quat_wxyz=None) -> np.ndarray:
        """World positions of named frames (links), ``(len(frames), 3)`` m."""
        pin = require("pinocchio", "robot")
        model = self.model()
        data = model.createData()
        pin.framesForwardKinematics(model, data, self.full_configuration(joint_q, root_pos, root_quat_wxyz))
        out = []
        for f in frames:
            if not model.existFrame(f):
                raise RobotModelError(f"frame {f!r} is not in {self.resolved_urdf().name}")
            out.append(data.oMf[model.getFrameId(f)].translation.copy())
        return np.array(out)

    def sphere_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """Parent joint index and centre offset in that joint's frame, per sphere.

        Returns:
            ``(S,)`` int joint ids and ``(S, 3)`` offsets in m; cached.
        """
        if "sphere_joints" not in self._cache:
            if self.spheres is None:
                raise RobotModelError(f"{self.name} has no sphere model; pass spheres= to from_urdf")
            require("pinocchio", "robot")
            model = self.model()
            jids, offs = [], []
            for link, off in zip(self.spheres.links, self.spheres.offsets):
                if not model.existFrame(link):
                    raise RobotModelError(f"sphere link {link!r} is not a frame of {self.resolved_urdf().name}")
                fr = model.frames[model.getFrameId(link)]
                jids.append(fr.parentJoint)
                offs.append(fr.placement.act(np.asarray(off, float)))
            self._cache["sphere_joints"] = (np.array(jids), np.array(offs))
        return self._cache["sphere_joints"]


def _per_joint(value, names, default, what) -> np.ndarray:
    if value is None:
        return np.full(len(names), default, float)
    if isinstance(value, Mapping):
        unknown = set(value) - set(names)
        if unknown:
            raise RobotModelError(f"{what}: unknown joints {sorted(unknown)}")
        return np.array([float(value.get(n, default)) for n in names])
    arr = np.asarray(value, float)
    if arr.shape != (len(names),):
        raise RobotModelError(f"{what} must have shape ({len(names)},), got {arr.shape}")
    return arr


def derive_acceleration_limits(model, nominal_q: np.ndarray, effort: np.ndarray, armature: np.ndarray) -> np.ndarray:
    """``effort_j * (M^-1)_jj`` at the nominal pose, rad/s^2, ``(n,)``.

    ``M`` is the floating-base joint-space inertia (CRBA) with the rotor armature
    added on the joint diagonal, so ``1 / (M^-1)_jj`` is the inertia the joint's
    motor sees when both sides of the joint are free to move (the free-floating
    robot). The bound is the largest acceleration full torque can give the joint
    from rest, without gravity or help from other joints; a reference above it
    cannot be tracked by the hardware. (The fixed-base ``effort / M_jj`` is 2-15x
    tighter for hips and waist and rejects ~3% of real clip frames.)
    """
    pin = require("pinocchio", "robot")
    data = model.createData()
    q = pin.neutral(model)
    q[7:] = nominal_q
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T  # Pinocchio fills the upper triangle only
    M[6:, 6:] += np.diag(armature)
    return effort * np.diag(np.linalg.inv(M))[6:]


def collision_geometry(model, urdf: Path):
    """Pinocchio COLLISION GeometryModel of ``urdf`` (meshes as BVH, primitives as is)."""
    pin = require("pinocchio", "robot")
    try:
        return pin.buildGeomFromUrdf(model, str(urdf), pin.COLLISION,
                                     package_dirs=[str(p) for p in package_dirs_for(urdf)])
    except Exception as exc:  # noqa: BLE001
        raise RobotModelError(f"cannot load the collision meshes of {urdf}: {exc}") from exc


def geometry_link(model, geom) -> str:
    """URDF link name of a Pinocchio geometry object."""
    return model.frames[geom.parentFrame].name


def adjacent_link_pairs(model, urdf: Path) -> set[tuple[str, str]]:
    """Link pairs joined by one joint, skipping links without collision geometry.

    Pinocchio merges fixed links into their parent joint, so links on the same
    joint never form a pair anyway; this lists the parent-child pairs SRDF files
    mark ``Adjacent`` (e.g. pelvis and torso through the geometry-less waist links).
    """
    gm = collision_geometry(model, urdf)
    links_of: dict[int, set[str]] = {}
    for g in gm.geometryObjects:
        links_of.setdefault(g.parentJoint, set()).add(geometry_link(model, g))
    pairs = set()
    for j, links in links_of.items():
        p = model.parents[j]
        while p > 0 and p not in links_of:
            p = model.parents[p]
        for a in links:
            for b in links_of.get(p, ()):
                pairs.add(tuple(sorted((a, b))))
    return pairs


def nominal_root_height(model, urdf: Path, nominal_q: np.ndarray) -> float:
    """Root z that puts the lowest collision-geometry point on z = 0, m.

    Uses the geometry AABBs at the nominal pose (spheres/cylinders exact, meshes by
    their vertices), so feet modelled as contact spheres land on the floor.
    """
    pin = require("pinocchio", "robot")
    gm = collision_geometry(model, urdf)
    data, gdata = model.createData(), gm.createData()
    q = pin.neutral(model)
    q[7:] = nominal_q
    pin.updateGeometryPlacements(model, data, gm, gdata, q)
    low = np.inf
    for g, M in zip(gm.geometryObjects, gdata.oMg):
        geo = g.geometry
        if hasattr(geo, "vertices"):
            v = np.asarray(geo.vertices())
            low = min(low, float((v @ M.rotation.T + M.translation)[:, 2].min()))
        else:
            geo.computeLocalAABB()
            r = float(np.max(np.abs(np.asarray(geo.aabb_local.max_) - np.asarray(geo.aabb_local.min_)))) / 2
            low = min(low, float(M.translation[2]) - r)
    return float(-low)


def load_allowed_pairs(path: "str | Path | Traversable") -> frozenset:
    """Read ``allowed_collision_pairs.toml``: ``[[allowed]] a=..., b=..., reason=...``."""
    data = _load_toml(path)
    try:
        return frozenset(tuple(sorted((str(p["a"]), str(p["b"])))) for p in data.get("allowed", []))
    except (KeyError, TypeError) as exc:
        raise RobotModelError(f"{path}: malformed allowed pair ({exc!r})") from exc


def convex_collision_model(spec: RobotSpec):
    """Coal convex hulls of the URDF collision geometry and the pairs to test, cached.

    Mesh geometries are replaced by their convex hulls (built once); primitives
    (the G1's foot spheres and shoulder cylinders) are kept. Pairs on the same
    joint and pairs in ``spec.allowed_pairs`` are excluded.

    Returns:
        ``(geometry_model, pairs)`` with ``pairs`` an ``(K, 2)`` int array of
        geometry indices, plus per-geometry bounding-sphere centres ``(G, 3)`` (in
        the parent joint frame) and radii ``(G,)`` m for a cheap pre-filter.
    """
    if "convex" not in spec._cache:
        require("coal", "robot")
        model = spec.model()
        gm = collision_geometry(model, spec.resolved_urdf())
        centres, radii = [], []
        for g in gm.geometryObjects:
            geo = g.geometry
            if hasattr(geo, "buildConvexHull"):
                # Not buildConvexRepresentation: that only relabels the mesh as a Convex
                # (no hull), and GJK's support search then hill-climbs the non-convex
                # mesh graph, stalls at local extremes and misses contacts (see
                # g1_limits/README.md, Agreement). qhull "Qt": triangulated output.
                geo.buildConvexHull(True, "Qt")
                g.geometry = geo.convex
                pts = np.asarray(geo.vertices())
            else:
                geo.computeLocalAABB()
                pts = np.array([np.asarray(geo.aabb_local.min_), np.asarray(geo.aabb_local.max_)])
            c = 0.5 * (pts.min(0) + pts.max(0))
            r = float(np.linalg.norm(pts - c, axis=1).max())
            centres.append(g.placement.act(c))
            radii.append(r)
        links = [geometry_link(model, g) for g in gm.geometryObjects]
        pairs = []
        for i in range(len(links)):
            for j in range(i + 1, len(links)):
                gi, gj = gm.geometryObjects[i], gm.geometryObjects[j]
                if gi.parentJoint == gj.parentJoint or tuple(sorted((links[i], links[j]))) in spec.allowed_pairs:
                    continue
                pairs.append((i, j))
        spec._cache["convex"] = (gm, np.array(pairs, int), np.array(centres), np.array(radii), tuple(links))
    return spec._cache["convex"]
