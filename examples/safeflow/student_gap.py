"""Where does the NFE-1 student depart from its teacher? (examples/safeflow/README.md, twelfth round)

* ``pairs``: on a teacher-pair cache (``train.py --teacher-cache``), the student's one-step end points against the
  teacher's: latent error, spread, the decoded pelvis-height change per action, and the held-out AUC of a critic
  trained to tell the two decoded segments apart.
* ``states``: streamed rollouts that mix teacher (``flow``, NFE 10) and student (``reflow``, NFE 1) segments under the
  same noises, and the teacher's segment at each of the student's own states.

``python -m examples.safeflow.student_gap pairs --checkpoint CK --cache P.npz``;
``python -m examples.safeflow.student_gap states --checkpoint CK --action squat``.
"""

from __future__ import annotations

import argparse
from typing import Callable

import numpy as np
import torch

from flowguard.protocols import Segment

PROMPTS = {"squat": ("squat", "squat a few times"), "step": ("step forward one time", "move one step ahead")}
SCHEDULES: dict[str, Callable[[int], str]] = {
    "student": lambda k: "S", "teacher": lambda k: "T",
    "teacher 12 -> student": lambda k: "T" if k < 12 else "S", "student 12 -> teacher": lambda k: "S" if k < 12 else "T",
}


def mixed_stream(teacher, student, embedding: np.ndarray, segments: int, seed: int,
                 schedule: Callable[[int], str], shadow: bool = False) -> tuple[Segment, np.ndarray]:
    """Segment k from ``teacher`` when ``schedule(k) == "T"``, else from ``student``, each under the noise seed
    :func:`rollout.stream` gives it, from the student's ``initial_history()``. With ``shadow``, also the pelvis-height
    change of each executed segment and of the teacher's segment from the same state and noise, (segments, 2) m."""
    from .rollout import segment_seed

    hist, parts, gaps = student.initial_history(), [], []
    clock = None  # a new stream's prompt clock (restore_clock(None) = start_stream), one for whichever model samples
    for k in range(segments):
        gen = teacher if schedule(k) == "T" else student
        noise = segment_seed(seed, k)
        gen.restore_clock(clock)
        seg = gen.sample(hist, embedding, seed=noise)
        if shadow:  # the teacher's segment from the same state, noise and clock
            teacher.restore_clock(clock)
            alt = teacher.sample(hist, embedding, seed=noise)
            gaps.append((seg.root_pos[-1, 2] - hist.root_pos[-1, 2], alt.root_pos[-1, 2] - hist.root_pos[-1, 2]))
        clock = gen.clock_state()  # advanced once from the state before the segment (the shadow read the same)
        parts.append(seg)
        hist = seg.tail(student.history_frames)
    return Segment.concat(parts), np.array(gaps, float).reshape(-1, 2)


def states(checkpoint: str, action: str, seeds: int = 5, frames: int = 300) -> None:
    from flowguard.encoders import get_encoder

    from . import load_pretrained
    from .fidelity import measure, shows_action

    student = load_pretrained("reflow", checkpoint=checkpoint)
    teacher = load_pretrained("flow", checkpoint=checkpoint)
    emb = get_encoder("minilm").encode(list(PROMPTS[action]))
    segments = -(-frames // student.future_frames)
    for name, schedule in SCHEDULES.items():
        shown, drops, gaps = [], [], []
        for e in emb:
            for seed in range(seeds):
                seg, g = mixed_stream(teacher, student, e, segments, seed, schedule, shadow=name == "student")
                m = measure(seg.joint_pos[:frames], seg.root_pos[:frames], seg.root_quat_wxyz[:frames], seg.fps)
                shown.append(shows_action(action, m))
                drops.append(m.pelvis_drop)
                gaps.append(g)
        line = f"{name:22s} shows {sum(shown)}/{len(shown)}, median pelvis drop {np.median(drops):.3f} m"
        g = np.concatenate(gaps)
        if len(g):
            line += (f"; per segment at the student's states: student {100 * g[:, 0].mean():+.2f} cm (sd "
                     f"{100 * g[:, 0].std():.2f}), teacher {100 * g[:, 1].mean():+.2f} cm (sd {100 * g[:, 1].std():.2f}), "
                     f"corr {np.corrcoef(g.T)[0, 1]:.2f}")
        print(line, flush=True)


def pairs(checkpoint: str, cache: str, critic_steps: int = 3000) -> None:
    from sklearn.metrics import roc_auc_score

    from . import load_pretrained
    from .adversarial import SegmentCritic, critic_loss

    d = np.load(cache, allow_pickle=False)
    z0, z1 = torch.from_numpy(d["z0"]), torch.from_numpy(d["z1"])
    hist, text, act = torch.from_numpy(d["cond_hist"]), torch.from_numpy(d["cond_text"]), d["pair_action"]
    model = load_pretrained("reflow", checkpoint=checkpoint).model
    chunks: dict[str, list] = {"zh": [], "real": [], "fake": []}
    with torch.no_grad():
        for s in range(0, len(z0), 4096):
            rows = slice(s, s + 4096)
            zh_rows = z0[rows] + model.reflow(z0[rows], torch.zeros(len(z0[rows])), hist[rows], text[rows])
            chunks["zh"].append(zh_rows)
            chunks["real"].append(model.decode_latent(hist[rows], z1[rows]))
            chunks["fake"].append(model.decode_latent(hist[rows], zh_rows))
    zh, real, fake = (torch.cat(chunks[k]) for k in ("zh", "real", "fake"))
    print(f"one-step latent MSE {float(((zh - z1) ** 2).mean()):.4f} (teacher path {float(((z1 - z0) ** 2).mean()):.4f}); "
          f"spread {float(zh.std(0).mean() / z1.std(0).mean()):.3f}x the teacher's")
    dz_t = ((real[:, -1, 7] - real[:, 0, 7]) * model.feat_std[7]).numpy()
    dz_s = ((fake[:, -1, 7] - fake[:, 0, 7]) * model.feat_std[7]).numpy()
    for a in np.unique(act):
        k = act == a
        if k.sum() > 100:
            print(f"  {a:22s} n={k.sum():5d} pelvis change teacher {100 * dz_t[k].mean():+.2f} +- {100 * dz_t[k].std():.2f} cm, "
                  f"student {100 * dz_s[k].mean():+.2f} +- {100 * dz_s[k].std():.2f} cm, corr {np.corrcoef(dz_t[k], dz_s[k])[0, 1]:.2f}")
    # a critic without spectral normalisation, trained on 80 % of the rows, judged on the other 20 %
    perm = np.random.default_rng(0).permutation(len(z0))
    tr, te = perm[: int(0.8 * len(perm))], perm[int(0.8 * len(perm)):]

    torch.manual_seed(0)
    critic = SegmentCritic(spectral=False)  # the training critic's shape, plain: as strong as it gets
    opt = torch.optim.Adam(critic.parameters(), 1e-3)
    for _ in range(critic_steps):
        i = tr[torch.randint(len(tr), (512,)).numpy()]
        loss = critic_loss(critic, real[i], fake[i], hist[i], text[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        sr, sf = critic(real[te], hist[te], text[te]).numpy(), critic(fake[te], hist[te], text[te]).numpy()
    y = np.r_[np.ones(len(te)), np.zeros(len(te))]
    print(f"held-out critic AUC, teacher vs student segments: {roc_auc_score(y, np.r_[sr, sf]):.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    p = sub.add_parser("pairs")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--cache", required=True)
    s = sub.add_parser("states")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--action", choices=sorted(PROMPTS), default="squat")
    s.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.what == "pairs":
        pairs(args.checkpoint, args.cache)
    else:
        states(args.checkpoint, args.action, args.seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
