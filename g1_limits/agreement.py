"""Agreement studies of the G1 self-collision models (prints rates; not a test).

    python g1_limits/agreement.py [--n 600] [--seed 0]

1. sphere model (margin 0.03 m) vs Coal convex hulls (margin 0) on poses drawn near the
   data: real clip frames plus N(0, 0.15 rad) joint noise, clipped into the limits.
2. Coal convex vs MuJoCo's own contact detection (mj_forward on the same URDF loaded with
   mujoco.MjSpec, meshes as MuJoCo's convex hulls). MuJoCo's parent-child filter is
   switched off so both sides test the same pairs: every pair except bodies welded to one
   joint and our allowed pairs. Rates are per pose and per (pose, link pair); every
   disagreeing pair is printed with both signed distances (m).
"""

from __future__ import annotations

import argparse
import os
import re
from collections import Counter
from pathlib import Path

import numpy as np

from flowguard.kinematic import KinematicScreen
from flowguard.robot import RobotSpec, convex_collision_model

HERE = Path(__file__).resolve().parent


def sample_poses(spec: RobotSpec, n: int, seed: int = 0) -> np.ndarray:
    """``(n, 29)`` clip frames plus N(0, 0.15 rad) noise, clipped into the limits."""
    root = Path(os.environ.get("FLOWGUARD_MOTIONS", HERE.parents[1] / "shared" / "motions"))
    frames = [np.load(f, allow_pickle=False)["joint_pos"] for f in sorted(root.glob("*.npz"))]
    rng = np.random.default_rng(seed)
    if frames:
        allq = np.concatenate(frames)
        base = allq[rng.integers(0, len(allq), n)]
    else:
        base = np.tile(spec.nominal_q, (n, 1))
    return np.clip(base + rng.normal(0, 0.15, base.shape), spec.q_min, spec.q_max)


def mujoco_model(spec: RobotSpec):
    """MuJoCo model of the spec's URDF with a free root; qpos = [xyz, wxyz, q_1..q_n].

    Collision geometry only (``discardvisual``), one body per link (``fusestatic`` off,
    so head/logo/pelvis_contour keep their names) and the parent-child contact filter
    disabled (the caller decides which pairs to skip).
    """
    import mujoco

    urdf = spec.resolved_urdf()
    text = re.sub(r'filename="package://[^"]*/meshes/', 'filename="', urdf.read_text())
    mesh_dir = next(p for p in urdf.resolve().parents if (p / "meshes").is_dir()) / "meshes"
    compiler = (f'<mujoco><compiler meshdir="{mesh_dir}" discardvisual="true" '
                'fusestatic="false" strippath="false"/></mujoco>')
    text, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + compiler, text, count=1)
    if n != 1:
        raise ValueError(f"{urdf}: no <robot> element")
    ms = mujoco.MjSpec.from_string(text)
    root = ms.worldbody.first_body()
    root.add_freejoint()
    m = ms.compile()
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    names = tuple(m.joint(i).name for i in range(1, m.njnt))
    if names != spec.joint_names:
        raise ValueError(f"MuJoCo joint order {names[:3]}... differs from the spec's {spec.joint_names[:3]}...")
    return m


def mujoco_pairs(spec: RobotSpec, m, qs: np.ndarray) -> list[dict]:
    """Per pose, ``{(link_a, link_b): dist}`` of MuJoCo contacts with dist < 0 (m).

    Skips geoms welded to one body chain (Pinocchio puts them on one joint) and
    ``spec.allowed_pairs``; keeps the deepest contact per link pair.
    """
    import mujoco

    d = mujoco.MjData(m)
    body = [m.body(i).name for i in range(m.nbody)]
    out = []
    for q in qs:
        d.qpos[:] = 0.0
        d.qpos[3] = 1.0  # identity root, w first
        d.qpos[7:] = q
        mujoco.mj_forward(m, d)
        hits: dict = {}
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            pair = tuple(sorted((body[b1], body[b2])))
            if c.dist < 0 and m.body_weldid[b1] != m.body_weldid[b2] and pair not in spec.allowed_pairs:
                hits[pair] = min(hits.get(pair, 0.0), float(c.dist))
        out.append(hits)
    return out


def convex_pairs(screen: KinematicScreen, qs: np.ndarray) -> list[set]:
    """Per pose, the link pairs the convex screen flags."""
    out = []
    for q in qs:
        r = screen.check(q[None], 0.02)
        out.append(set() if r.ok else {tuple(sorted(n.split("|"))) for n in r.violations["joint"]})
    return out


def coal_distance(spec: RobotSpec, q: np.ndarray, pair: tuple[str, str]) -> float:
    """Signed Coal distance (m, < 0 = penetration) of the link pair's hulls at pose q."""
    import coal
    import pinocchio as pin

    model = spec.model()
    gm, _, _, _, links = convex_collision_model(spec)
    data, gdata = model.createData(), gm.createData()
    pin.updateGeometryPlacements(model, data, gm, gdata, spec.full_configuration(q))
    best = np.inf
    for i in (k for k, l in enumerate(links) if l == pair[0]):
        for j in (k for k, l in enumerate(links) if l == pair[1]):
            res = coal.DistanceResult()
            best = min(best, coal.distance(gm.geometryObjects[i].geometry, gdata.oMg[i],
                                           gm.geometryObjects[j].geometry, gdata.oMg[j],
                                           coal.DistanceRequest(), res))
    return float(best)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="self-collision model agreement")
    ap.add_argument("--n", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    spec = RobotSpec.g1()
    qs = sample_poses(spec, args.n, args.seed)
    seqs = list(qs[:, None])
    sph = ~KinematicScreen(spec, checks=("self_collision",)).check_batch(seqs, 0.02).ok
    screen = KinematicScreen(spec, checks=("self_collision",), collision="convex")
    cvx = ~screen.check_batch(seqs, 0.02).ok
    print(f"{args.n} poses near the data: spheres collide {sph.mean():.3f}, convex {cvx.mean():.3f}")
    print(f"sphere vs convex agreement {np.mean(sph == cvx):.3f} "
          f"(sphere-only {np.mean(sph & ~cvx):.3f}, convex-only {np.mean(cvx & ~sph):.3f})")
    try:
        mj_hits = mujoco_pairs(spec, mujoco_model(spec), qs)
    except Exception as exc:  # noqa: BLE001 - report, do not hide
        print(f"MuJoCo comparison failed: {exc!r}")
        return 1
    mj = np.array([bool(h) for h in mj_hits])
    print(f"convex vs MuJoCo agreement {np.mean(mj == cvx):.3f} (MuJoCo-only {np.mean(mj & ~cvx):.3f}, "
          f"convex-only {np.mean(cvx & ~mj):.3f}; MuJoCo collides {mj.mean():.3f})")
    cv_hits = convex_pairs(screen, qs)
    n_both = sum(len(c & set(h)) for c, h in zip(cv_hits, mj_hits))
    only = [(t, p, "MuJoCo", mj_hits[t][p]) for t in range(len(qs)) for p in set(mj_hits[t]) - cv_hits[t]]
    only += [(t, p, "convex", np.nan) for t in range(len(qs)) for p in cv_hits[t] - set(mj_hits[t])]
    print(f"(pose, pair) hits: both {n_both}, MuJoCo-only {sum(o[2] == 'MuJoCo' for o in only)}, "
          f"convex-only {sum(o[2] == 'convex' for o in only)}")
    for t, pair, who, dmj in sorted(only):
        print(f"  pose {t:4d} {who}-only {pair[0]}|{pair[1]}: MuJoCo dist {dmj:+.2e}, "
              f"Coal distance {coal_distance(spec, qs[t], pair):+.2e} m")
    print("pairs in collision (both):", Counter(p for c, h in zip(cv_hits, mj_hits) for p in c & set(h)).most_common(6))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
