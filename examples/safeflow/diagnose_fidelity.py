"""Where is an action's physical signature lost? Real clip -> VAE -> teacher -> student (prints a report).

    python -m examples.safeflow.diagnose_fidelity [--checkpoint PATH] [--parts clips vae seeds gap]
        [--actions single_foot_balance dance jump_forward side_jump] [--seeds 0 1 2] [--out FILE.csv]

1. ``clips``: the ceiling. Signature of each real clip of an action, on the whole clip and on its
   6 s (300-frame) windows (stride 1 s): the rollouts are 6 s long.
2. ``vae``: the VAE ceiling. Each clip streamed primitive by primitive (8 frames, the root
   integrated from the decoded frames, as deployment does): *teacher-forced* (the true history
   features, latent = encoder of the true window) and *autoregressive* (the history re-encoded from
   the decoded frames as deployment builds it, latent = encoder of (that history, the true future):
   the rollout-training target). Signature of the reconstruction, whole clip and 6 s windows.
3. ``seeds``: flow (NFE 10), guided teacher and the reflow student, several seeds, on the dev
   phrasings of the actions and on their training prompts (``labels.tsv``); the seed fixes z0 of
   every primitive, so teacher and student rollouts of one seed start each primitive from the same
   noise.
4. ``gap``: the distillation gap, on the states the student visits (every 4th primitive of its
   rollouts of the dev phrasings) and on the real clips' histories (with a training prompt). Per state: the student's one-step latent z_s(z0), the guided teacher's z_t(z0) from the
   same noise, and z_t(z0') from other noise. gap = |z_s - z_t| / |z_t(z0) - z_t(z0')| (0: the
   student copies its teacher; ~1: no closer than another teacher sample), and spread = the
   student's latent spread over z0 / the teacher's (< 1: the student averages modes, which damps
   flights and single support).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .fidelity import HERE, measure, read_prompt_set, shows_action
from .fidelity_eval import write_rows

ACTIONS = ("single_foot_balance", "dance", "jump_forward", "side_jump")
WINDOW_FRAMES = 300  # the fidelity rollouts' length (6 s at 50 fps)
WINDOW_STRIDE = 50


def window_hit_rate(action: str, joint_pos, root_pos, root_quat, soles=None,
                    frames: int = WINDOW_FRAMES, stride: int = WINDOW_STRIDE) -> float:
    """Share of the motion's ``frames``-long windows (every ``stride`` frames; the whole motion
    when shorter) that show ``action``'s signature. Inputs: (T, 29) rad, (T, 3) m, (T, 4) wxyz,
    optional (T, 2) sole heights, m."""
    from .fidelity import sole_heights

    joint_pos, root_pos, root_quat = (np.asarray(a, float) for a in (joint_pos, root_pos, root_quat))
    soles = sole_heights(joint_pos, root_pos, root_quat) if soles is None else np.asarray(soles, float)
    starts = range(0, max(len(joint_pos) - frames, 0) + 1, stride)
    hits = [shows_action(action, measure(joint_pos[s:s + frames], root_pos[s:s + frames], root_quat[s:s + frames],
                                         soles=soles[s:s + frames])) for s in starts]
    return float(np.mean(hits))


def clip_features(kin, clip) -> np.ndarray:
    """(T, 56) unnormalised features of a whole clip (increments are true frame differences)."""
    from .data import FPS
    from .features import encode, foot_contacts

    return encode(clip.joint_pos, clip.root_pos, clip.root_quat,
                  foot_contacts(kin, clip.joint_pos, clip.root_pos, clip.root_quat, FPS))


def vae_stream(model, kin, clip, autoregressive: bool) -> tuple:
    """A clip rebuilt by the VAE, 8 frames at a time from frames 0-1 (see the module docstring, part 2).

    Returns (joint_pos (T, 29), root_pos (T, 3), root_quat (T, 4)) for frames 0 .. 2 + 8k - 1:
    the two true start frames, then the decoded primitives.
    """
    from .data import FPS, T_FUT, T_HIST
    from .features import INCREMENTAL, decode, euler_zyx_to_quat, history_features, quat_to_euler_zyx

    f = torch.from_numpy(clip_features(kin, clip))
    fn = (f - model.feat_mean) / model.feat_std
    jp, rp, rq = [clip.joint_pos[:T_HIST]], [clip.root_pos[:T_HIST]], [clip.root_quat[:T_HIST]]
    yaw = quat_to_euler_zyx(clip.root_quat[:T_HIST])[:, 2]
    yaw0, xy0 = torch.tensor([yaw[-1]]), torch.tensor(clip.root_pos[None, T_HIST - 1, :2])
    true_hist = lambda s: _copy_first(fn[s - T_HIST:s].clone(), INCREMENTAL)  # noqa: E731
    hist = true_hist(T_HIST)
    with torch.no_grad():
        for s in range(T_HIST, len(f) - T_FUT + 1, T_FUT):
            if not autoregressive:
                hist = true_hist(s)
            window = torch.cat([hist, fn[s:s + T_FUT]])[None]
            mu, _ = model.vae.encode(window)
            fut = model.vae.decode(hist[None], mu) * model.feat_std + model.feat_mean
            q, root, rpy = decode(fut.double(), yaw0.double(), xy0.double())
            q, root, rpy = q[0].numpy(), root[0].numpy(), rpy[0].numpy()
            jp.append(q)
            rp.append(root)
            rq.append(euler_zyx_to_quat(rpy))
            yaw0, xy0 = torch.tensor([rpy[-1, 2]]), torch.tensor(root[None, -1, :2])
            if autoregressive:  # re-encoded from the executed frames, as SafeFlowGenerator.make_cond does
                h = history_features(kin, q[-T_HIST:], root[-T_HIST:], euler_zyx_to_quat(rpy[-T_HIST:]), FPS)
                hist = (torch.from_numpy(h) - model.feat_mean) / model.feat_std
    return np.concatenate(jp), np.concatenate(rp), np.concatenate(rq)


def _copy_first(h: torch.Tensor, incremental) -> torch.Tensor:
    h[0, incremental] = h[1, incremental]  # what inference sees for the first history frame
    return h


def _rule_of(actions) -> dict:
    """data action (labels.tsv) -> the prompt-set action whose signature it is judged by
    (``fidelity.ACCEPTED``: e.g. the apt and waltz clips are dances)."""
    from .fidelity import ACCEPTED

    return {d: a for a in actions for d in ACCEPTED.get(a, (a,))}


def training_prompts(actions) -> list:
    """(action, prompt) rows of ``labels.tsv`` whose clip's action is accepted for one of
    ``actions`` (each prompt once; the row's action is the prompt-set action)."""
    from .data import default_motions_dir, read_labels

    rule_of, seen = _rule_of(actions), {}
    for _, (action, prompts) in sorted(read_labels(default_motions_dir()).items()):
        if action in rule_of:
            for p in prompts:
                seen.setdefault((rule_of[action], p), None)
    return list(seen)


def _summary_measures(m) -> dict:
    return dict(single_support_s=m.single_support_s, flight_frames=m.flight_frames, drift=round(m.drift, 3),
                fwd_max=round(m.fwd_max, 3), lat_max=round(m.lat_max, 3), joint_speed=round(m.joint_speed, 3),
                foot_max=round(m.foot_max, 3), pelvis_min=round(m.pelvis_min, 3))


def part_clips_and_vae(gen, actions, parts, log) -> list:
    from .data import load_clips

    rows = []
    rule_of = _rule_of(actions)
    clips = [c for c in load_clips(kin=gen.kin) if c.action in rule_of]
    for c in clips:
        action = rule_of[c.action]
        srcs = []
        if "clips" in parts:
            srcs.append(("real", (c.joint_pos, c.root_pos, c.root_quat)))
        if "vae" in parts:
            srcs.append(("vae_teacher_forced", vae_stream(gen.model, gen.kin, c, autoregressive=False)))
            srcs.append(("vae_autoregressive", vae_stream(gen.model, gen.kin, c, autoregressive=True)))
        for name, (jp, rp, rq) in srcs:
            m = measure(jp, rp, rq)
            row = dict(part=name, action=action, prompt=c.name, seed="", signature=int(shows_action(action, m)),
                       window_hit=round(window_hit_rate(action, jp, rp, rq), 3), **_summary_measures(m))
            rows.append(row)
            log(f"{name:20s} {c.name:36s} sig {row['signature']} 6s-windows {row['window_hit']:.2f} "
                f"single {m.single_support_s:.2f} s flight {m.flight_frames} drift {m.drift:.2f} "
                f"lat {m.lat_max:.2f} fwd {m.fwd_max:.2f} jspeed {m.joint_speed:.2f}")
    return rows


def part_seeds(checkpoint, prompt_rows, variants, seeds, frames, log, cfg=None) -> list:
    from flowguard.encoders import get_encoder

    from . import load_pretrained
    from .rollout import stream

    emb = get_encoder("minilm").encode([p for _, _, p in prompt_rows])
    rows = []
    for variant in variants:
        gen = load_pretrained(variant, checkpoint=checkpoint, **({"cfg": tuple(cfg)} if cfg else {}))
        tag = variant if not cfg or variant == "reflow" else f"{variant}@cfg{cfg[0]:g}-{cfg[1]:g}"
        for (src, action, prompt), e in zip(prompt_rows, emb):
            for seed in seeds:
                seg = stream(gen, e, frames, seed=seed)
                m = measure(seg.joint_pos, seg.root_pos, seg.root_quat_wxyz)
                rows.append(dict(part=f"{tag}:{src}", action=action, prompt=prompt, seed=seed,
                                 signature=int(shows_action(action, m)), window_hit="", **_summary_measures(m)))
                log(f"{variant:6s} {src:5s} {action:20s} {prompt[:32]:32s} seed {seed} sig {rows[-1]['signature']} "
                    f"single {m.single_support_s:.2f} flight {m.flight_frames} drift {m.drift:.2f} "
                    f"lat {m.lat_max:.2f} fwd {m.fwd_max:.2f} jspeed {m.joint_speed:.2f}")
    return rows


def distillation_gap(teacher, student, cond: dict, z0: torch.Tensor, z0_other: torch.Tensor) -> tuple:
    """(gap, spread) of one condition (batch 1, the student's ``make_cond``) over K noises:
    ``z0``, ``z0_other`` (K, D). The teacher runs at its own CFG (``teacher.cfg``), the student
    at the condition's (1 -> 1: the guidance scale is distilled into it).

    gap: mean |z_s(z0) - z_t(z0)| / mean |z_t(z0) - z_t(z0_other)|; spread: mean distance of the
    student's samples to their mean / the same for the teacher's (see the module docstring).
    """
    from .generator import integrate

    K = z0.shape[0]
    c = {k: v.expand(K, *v.shape[1:]) for k, v in cond.items()}
    ct = dict(c, cfg=torch.tensor([list(teacher.cfg)], dtype=torch.float32).expand(K, 2))
    z_t = integrate(teacher.model, teacher.net, z0, ct, teacher.nfe, teacher.guidance).detach()
    z_t2 = integrate(teacher.model, teacher.net, z0_other, ct, teacher.nfe, teacher.guidance).detach()
    z_s = integrate(student.model, student.net, z0, c, student.nfe, None).detach()
    gap = (z_s - z_t).norm(dim=1).mean() / (z_t - z_t2).norm(dim=1).mean()
    spread = lambda z: (z - z.mean(0)).norm(dim=1).mean()  # noqa: E731
    return float(gap), float(spread(z_s) / spread(z_t))


def gap_on_histories(teacher, student, histories: list, embedding, k_noise: int, g: torch.Generator) -> tuple:
    """Mean (gap, spread) of :func:`distillation_gap` over ``histories`` (Segments of >= 2 frames)."""
    gaps, spreads = [], []
    for h in histories:
        cond = student.make_cond(h, embedding)
        z0 = torch.randn(k_noise, student.model.config["latent_dim"], generator=g)
        z0b = torch.randn(k_noise, student.model.config["latent_dim"], generator=g)
        gp, sp = distillation_gap(teacher, student, cond, z0, z0b)
        gaps.append(gp)
        spreads.append(sp)
    return float(np.mean(gaps)), float(np.mean(spreads))


def _cut(seg_or_clip, every: int, frames: int) -> list:
    """Two-frame histories every ``every`` frames of a Segment or Clip (its first ``frames``)."""
    from flowguard.protocols import Segment

    jp = getattr(seg_or_clip, "joint_pos")
    rp = getattr(seg_or_clip, "root_pos")
    rq = getattr(seg_or_clip, "root_quat_wxyz", None)
    rq = getattr(seg_or_clip, "root_quat") if rq is None else rq
    n = min(len(jp), frames)
    return [Segment(jp[s - 2:s], rp[s - 2:s], rq[s - 2:s], 50.0) for s in range(2, n - 8, every)]


def part_gap(checkpoint, prompt_rows, actions, frames, k_noise, log) -> list:
    """Distillation gap on the student's own rollouts (dev phrasings) and on the real clips'
    histories (each clip with its first training prompt), against the guided teacher (the one
    distilled) and the unguided NFE-10 flow."""
    from flowguard.encoders import get_encoder

    from . import load_pretrained
    from .data import load_clips
    from .rollout import stream

    student = load_pretrained("reflow", checkpoint=checkpoint)
    enc = get_encoder("minilm")
    rule_of = _rule_of(actions)
    clips = [c for c in load_clips(kin=student.kin) if c.action in rule_of]
    jobs = []  # (states, action, prompt, embedding, histories)
    for (src, action, prompt), e in zip(prompt_rows, enc.encode([p for _, _, p in prompt_rows])):
        jobs.append(("student", action, prompt, e, _cut(stream(student, e, frames, seed=0), 32, frames)))
    for c, e in zip(clips, enc.encode([c.prompts[0] for c in clips])):
        jobs.append(("data", rule_of[c.action], f"{c.name}: {c.prompts[0]}", e, _cut(c, 48, 10 ** 6)[:12]))
    rows = []
    for teacher_variant in ("guided", "flow"):
        teacher = load_pretrained(teacher_variant, checkpoint=checkpoint)
        g = torch.Generator().manual_seed(0)
        for states, action, prompt, e, hs in jobs:
            gp, sp = gap_on_histories(teacher, student, hs, e, k_noise, g)
            rows.append(dict(part=f"gap_vs_{teacher_variant}_on_{states}", action=action, prompt=prompt, seed=0,
                             signature="", window_hit="", gap=round(gp, 3), spread=round(sp, 3)))
            log(f"gap vs {teacher_variant:6s} on {states:7s} {action:20s} {prompt[:40]:40s} gap {gp:.2f} spread {sp:.2f}")
    return rows


def summarise(rows: list) -> str:
    """Per action and part: signature share (and mean 6 s window hit rate / gap, spread where measured)."""
    parts = list(dict.fromkeys(r["part"] for r in rows))
    actions = list(dict.fromkeys(r["action"] for r in rows))
    lines = ["| part | " + " | ".join(actions) + " |", "|---|" + "---|" * len(actions)]
    for p in parts:
        cells = []
        for a in actions:
            rs = [r for r in rows if r["part"] == p and r["action"] == a]
            if not rs:
                cells.append("-")
            elif "gap" in rs[0]:
                cells.append(f"gap {np.mean([r['gap'] for r in rs]):.2f} / spread {np.mean([r['spread'] for r in rs]):.2f}")
            else:
                sig = np.mean([r["signature"] for r in rs])
                wh = [r["window_hit"] for r in rs if r["window_hit"] != ""]
                cells.append(f"{100 * sig:.0f} % (n {len(rs)})" + (f", 6 s windows {100 * np.mean(wh):.0f} %" if wh else ""))
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--parts", nargs="+", default=["clips", "vae", "seeds", "gap"],
                    choices=["clips", "vae", "seeds", "gap"])
    ap.add_argument("--actions", nargs="+", default=list(ACTIONS))
    ap.add_argument("--variants", nargs="+", default=["flow", "guided", "reflow"], choices=["flow", "guided", "reflow"])
    ap.add_argument("--prompts", nargs="+", default=["dev", "train"], choices=["dev", "train"],
                    help="dev phrasings (dev_prompts.tsv) and/or the training prompts of labels.tsv")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=WINDOW_FRAMES)
    ap.add_argument("--cfg", type=float, nargs=2, default=None, metavar=("START", "END"),
                    help="seeds: CFG of the flow/guided variants (default: the checkpoint's)")
    ap.add_argument("--noise", type=int, default=16, help="gap: noises per condition")
    ap.add_argument("--out", type=Path, default=None, help="CSV of every row (a .md summary next to it)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    from . import load_pretrained

    rows = []
    if {"clips", "vae"} & set(args.parts):
        rows += part_clips_and_vae(load_pretrained("reflow", checkpoint=args.checkpoint), args.actions, args.parts, log)
    prompt_rows = []
    if "dev" in args.prompts:
        prompt_rows += [("dev", a, p) for a, p in read_prompt_set(HERE / "dev_prompts.tsv") if a in args.actions]
    if "train" in args.prompts:
        prompt_rows += [("train", a, p) for a, p in training_prompts(args.actions)]
    if "seeds" in args.parts:
        rows += part_seeds(args.checkpoint, prompt_rows, args.variants, args.seeds, args.frames, log, args.cfg)
    if "gap" in args.parts:
        rows += part_gap(args.checkpoint, [r for r in prompt_rows if r[0] == "dev"], args.actions, args.frames,
                         args.noise, log)
    table = summarise(rows)
    print(table)
    if args.out:
        write_rows(args.out, rows, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
