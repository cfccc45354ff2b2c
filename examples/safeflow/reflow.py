"""Physics-aware reflow: (z0, z1_guided) pairs from the guided teacher (NFE 10), then
fine-tuning a copy of the velocity field on the straight paths for NFE = 1 deployment."""

from __future__ import annotations

import time

import numpy as np
import torch

from .generator import SafeFlowModel, integrate
from .guidance import GuidanceConfig, PhysicsCost, decoded_frames


def teacher_pairs(model: SafeFlowModel, cost: PhysicsCost, cond: dict, guidance: GuidanceConfig,
                  nfe: int = 10, batch: int = 512, seed: int = 0, log=print, guided: bool = True) -> tuple:
    """Run the guided teacher on every row of ``cond`` (dict of (N, ...) tensors); returns (z0, z1).
    ``guided=False``: the CFG flow alone, without the physics term (the student then meets the
    physics cost only through its own loss, ``train.py --student-cost``)."""
    g = torch.Generator().manual_seed(seed)
    N = cond["hist"].shape[0]
    z0 = torch.randn(N, model.config["latent_dim"], generator=g)
    z1 = torch.empty_like(z0)
    t0 = time.time()
    for s in range(0, N, batch):
        c = {k: v[s:s + batch] for k, v in cond.items()}
        z1[s:s + batch] = integrate(model, model.flow, z0[s:s + batch], c, nfe, (cost, guidance) if guided else None).detach()
        if s // batch % 10 == 0:
            log(f"  teacher {s + batch}/{N} pairs, {time.time() - t0:.0f} s")
    return z0, z1


def repeat_rows(cond: dict, k: int) -> dict:
    """Every row of ``cond`` (dict of (N, ...) tensors) ``k`` times in a row, (N * k, ...): the same
    condition labelled by :func:`teacher_pairs` under ``k`` independent noises. ``k = 1``: ``cond``."""
    if k == 1:
        return cond
    return {key: v.repeat_interleave(k, 0) for key, v in cond.items()}


def flow_loss(net, z1, hist, text, text_mask=None, hist_mask=None, still=None, still_weight: float = 0.0,
              decoder=None) -> torch.Tensor:
    """The rectified-flow loss of the velocity field ``net`` on data latents ``z1`` (B, D): noise z0 ~ N(0, I)
    and times u ~ U[0, 1) are drawn (in that order), and v(z_u, u) is regressed on z1 - z0 at
    z_u = u z1 + (1 - u) z0. ``text_mask`` / ``hist_mask`` (B,) bool: False = the null text / history (CFG).

    With ``still`` (B,) bool (the rows commanded "stand", text and history kept), ``still_weight`` > 0 and
    ``decoder`` (a SafeFlowModel), those rows' straight-path end point z_u + (1 - u) v also pays
    :func:`root_motion` of its decoded frames, scaled by the rows' share of the batch (the student's still
    loss, :func:`reflow_loss`, on the teacher): "stand" is a root at rest from whatever history the rows
    carry, the rollout pool's drifted ones included, where the data alone leaves a small per-step bias that
    integrates into drift over a long stand.
    """
    B = z1.shape[0]
    z0 = torch.randn_like(z1)
    u = torch.rand(B)
    zu = u[:, None] * z1 + (1 - u[:, None]) * z0
    v = net(zu, u, hist, text, text_mask, hist_mask)
    loss = ((v - (z1 - z0)) ** 2).mean()
    if still_weight > 0 and still is not None and bool(still.any()):
        if decoder is None:
            raise ValueError("the still term decodes the end point: pass the decoder")
        z_hat = zu[still] + (1 - u[still, None]) * v[still]
        loss = loss + still_weight * root_motion(decoder, hist[still], z_hat).mean() * still.float().mean()
    return loss


def commanded_stand(net, text: torch.Tensor, stand_embeddings: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the condition rows ``text`` (the embedding, with a clocked field's clock after it) whose
    prompt is one of ``stand_embeddings`` (S, 384), the prompts the stand windows carry."""
    return torch.cdist(net.split_condition(text)[0], stand_embeddings).min(1).values < 1e-5


def reflow_loss(net, z0, z1, hist, text, u0_frac: float = 0.5, decoder=None, dec_weight: float = 0.0,
                feat_weight=None, still_mask=None, still_weight: float = 0.0, still_joint_weight: float = 0.0,
                cost=None, cost_cond=None,
                cost_weight: float = 0.0, skate=None, skate_weight: float = 0.0, adversary=None,
                adv_weight: float = 0.0, matcher=None, dmd_weight: float = 0.0) -> torch.Tensor:
    """Straight-path loss; a share of the times is u = 0, the only time NFE = 1 evaluates.

    With ``decoder`` (a SafeFlowModel), the one-step sample z0 + v(z0, 0) is also decoded and its
    8 frames are compared to the teacher's decoded frames (normalised features, weighted by
    ``feat_weight`` (56,)): a latent error the decoder amplifies into root motion, which
    integrates into drift, costs what it costs on the robot, not only in latent units.

    With ``still_mask`` (B,) bool (the rows commanded "stand") and ``still_weight`` > 0, those rows'
    decoded one-step sample also pays :func:`root_motion` (mm and mrad per frame, squared): "stand"
    means a root at rest, whatever small velocity the teacher's label or the history carries.
    ``still_joint_weight`` > 0 adds their :func:`joint_motion` (mrad per frame, squared) likewise: a root
    pinned alone is kept still by lifting a foot (measured, twentieth round); the joints at rest forbid it.

    With ``cost`` (a :class:`PhysicsCost`), ``cost_cond`` (the rows' executed history frames:
    ``hist``, ``hist_q``, ``hist_root``, ``hist_rpy``) and ``cost_weight`` > 0, the student's own
    one-step sample pays the teacher's physics cost C(Dec(z_hat)) (its mean over the batch): the
    guidance the teacher applies along its path becomes a loss on the student's end point, so the
    student learns the barrier where it does not copy the teacher (a barrier-only cost is zero on a
    safe segment and adds nothing there).

    With ``skate`` (a :class:`guidance.FootSkate`), ``cost_cond`` and ``skate_weight`` > 0, the one-step
    sample also pays its foot skating (mean over the batch): root motion the legs do not carry.

    With ``adversary`` (an :class:`adversarial.Adversary`) and ``adv_weight`` > 0, the rows at u = 0
    (the one-step samples NFE 1 deploys) also pay the critic's generator loss: their decoded segments
    against the teacher's decoded segments of the same rows, given history and text (the critic is
    updated once per call first).

    With ``matcher`` (a :class:`distribution_matching.DistributionMatcher`) and ``dmd_weight`` > 0, the
    one-step samples (rows at u = 0) also pay the distribution-matching loss in latent space (the fake
    field is fitted to them once per call first); no decoder is needed for it.
    """
    B = z0.shape[0]
    u = torch.rand(B)
    u = torch.where(torch.rand(B) < u0_frac, torch.zeros_like(u), u)
    zu = u[:, None] * z1 + (1 - u[:, None]) * z0
    v = net(zu, u, hist, text)
    loss = ((v - (z1 - z0)) ** 2).mean()
    z_hat = zu + (1 - u[:, None]) * v  # the straight path's end point from (zu, u): the one-step sample at u = 0
    use_dec = dec_weight > 0
    use_cost = cost is not None and cost_weight > 0
    use_still = (still_weight > 0 or still_joint_weight > 0) and still_mask is not None and bool(still_mask.any())
    use_skate = skate is not None and skate_weight > 0
    one_step = u == 0
    use_adv = adversary is not None and adv_weight > 0 and int(one_step.sum()) >= 2
    if matcher is not None and dmd_weight > 0 and int(one_step.sum()) >= 2:
        m = one_step
        loss = loss + dmd_weight * matcher.student_loss(z_hat[m], hist[m], text[m])
    if decoder is None or not (use_dec or use_cost or use_still or use_skate or use_adv):
        return loss
    fut_hat = decoder.decode_latent(hist, z_hat)  # decoded once for all the terms below
    if use_dec or use_adv:
        with torch.no_grad():
            target = decoder.decode_latent(hist, z1)
    if use_adv:
        m = one_step
        loss = loss + adv_weight * adversary.student_loss(target[m], fut_hat[m], hist[m], text[m])
    if use_dec:
        err = (fut_hat - target) ** 2
        loss = loss + dec_weight * (err * (1 if feat_weight is None else feat_weight)).mean()
    if use_cost or use_skate:  # the executed frames, decoded once for both costs
        frames = decoded_frames(fut_hat, cost_cond, decoder.feat_mean, decoder.feat_std)
    if use_cost:
        loss = loss + cost_weight * cost(*frames).mean()
    if use_skate:
        loss = loss + skate_weight * skate(*frames).mean()
    if use_still:
        stand_fut, share = fut_hat[still_mask], still_mask.float().mean()
        for weight, features in ((still_weight, _ROOT_DELTAS), (still_joint_weight, _JOINT_DELTAS)):
            if weight > 0:
                loss = loss + weight * _motion_of(decoder, stand_fut, features).mean() * share
    return loss


def root_motion(decoder, hist, z) -> torch.Tensor:
    """(B,) mean squared root motion per frame of the decoded latents: pelvis xy displacement in mm
    and yaw change in mrad (features 5:7 and 4, de-normalised with ``decoder.feat_mean/std``)."""
    return _motion_of(decoder, decoder.decode_latent(hist, z), _ROOT_DELTAS)


def joint_motion(decoder, hist, z) -> torch.Tensor:
    """(B,) mean squared joint motion per frame of the decoded latents: the 23 modelled joints' angle
    deltas in mrad (features 33:56, de-normalised with ``decoder.feat_mean/std``)."""
    return _motion_of(decoder, decoder.decode_latent(hist, z), _JOINT_DELTAS)


_ROOT_DELTAS = slice(4, 7)     # yaw change, pelvis xy displacement (features.py)
_JOINT_DELTAS = slice(33, 56)  # the 23 joints' angle deltas


def _motion_of(decoder, fut_n, features: slice) -> torch.Tensor:
    """(B,) mean over frames and ``features`` of the de-normalised per-frame deltas, in milli-units, squared."""
    f = fut_n * decoder.feat_std + decoder.feat_mean
    return (1e3 * f[..., features]).pow(2).mean(dim=(1, 2))


def pair_disagreement(net, pairs: dict, batch: int = 4096, relative: bool = False) -> torch.Tensor:
    """Per-pair squared error (N,) of ``net``'s one-step (NFE 1) sample against the teacher's.

    ``pairs`` holds ``z0``, ``z1`` (N, latent) and the conditions ``hist``, ``text``; the error
    is the mean over latent elements of (z0 + v(z0, 0) - z1)^2, in latent units: the pairs on
    which the student does *not* yet reproduce its teacher. With ``relative`` it is divided by
    the teacher's own displacement mean((z1 - z0)^2), so the share of the path the student
    misses: the absolute error is largest on dance and crawl, whose teacher paths are longest
    (measured), not on the balance and jumps the student loses.
    """
    out = torch.empty(len(pairs["z0"]))
    with torch.no_grad():
        for s in range(0, len(out), batch):
            z0, z1 = pairs["z0"][s:s + batch], pairs["z1"][s:s + batch]
            v = net(z0, torch.zeros(len(z0)), pairs["hist"][s:s + batch], pairs["text"][s:s + batch])
            out[s:s + batch] = ((z0 + v - z1) ** 2).mean(1)
            if relative:
                out[s:s + batch] /= ((z1 - z0) ** 2).mean(1).clamp_min(1e-8)
    return out


def hard_pair_weights(err: torch.Tensor, share: float) -> torch.Tensor:
    """Draw probabilities (N,) for the distillation batches: ``(1 - share)`` spread uniformly,
    ``share`` in proportion to each pair's disagreement ``err`` (N,) >= 0 (prioritised replay).

    ``share = 0`` is the uniform draw of the shipped recipe; a share outside [0, 1], or errors
    that are negative or not finite, raise ValueError (a NaN would silently skew every draw).
    """
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"hard-pair share must be in [0, 1], got {share}")
    if err.ndim != 1 or len(err) == 0 or not bool(torch.isfinite(err).all()) or bool((err < 0).any()):
        raise ValueError("pair disagreement must be a non-empty 1-D tensor of finite values >= 0")
    uniform = torch.full_like(err, 1.0 / len(err))
    total = float(err.sum())
    hard = err / total if total > 0 else uniform
    return (1.0 - share) * uniform + share * hard


def rollout_conditions(model: SafeFlowModel, embeddings: np.ndarray, n: int, frames: int = 400,
                       seed: int = 0, weights: np.ndarray | None = None, cfg: tuple = (5.0, 3.0),
                       nominal_share: float = 0.0, prompt_cfg: torch.Tensor | None = None) -> dict:
    """Teacher conditions from closed-loop rollouts of ``model``'s current reflow student.

    Dataset windows almost never self-collide, so pairs drawn only from them teach the student
    nothing about leaving the slowly drifting, hand-in-pelvis poses its own rollouts reach; these
    histories (the student's visited states, DAgger-style) are where the guided teacher's
    collision barrier acts. ``embeddings`` (P, 384) are training prompts; returns ``n`` rows in
    the layout of :func:`teacher_pairs`'s ``cond`` with the teacher's CFG ``cfg`` (start, end). ``weights``
    (P,) are the prompts' sampling probabilities (default uniform). A clocked model's rows carry the
    rollout's own clock (frames since its start at each cut). ``nominal_share``: the share of rollouts that
    start from the nominal pose (``SafeFlowGenerator.nominal_history``, where flowguard's stand fallback
    ends and the next prompt begins) rather than the data's standing pose, drawn from a stream of its own.
    ``prompt_cfg`` (P, 2): each prompt's own CFG (start, end) instead of ``cfg`` (``train.py --action-cfg``).
    """
    from flowguard.protocols import Segment

    if prompt_cfg is not None and tuple(prompt_cfg.shape) != (len(embeddings), 2):
        raise ValueError(f"prompt_cfg: want ({len(embeddings)}, 2), one (start, end) per prompt; got {tuple(prompt_cfg.shape)}")

    from .generator import SafeFlowGenerator
    from .rollout import stream

    gen = SafeFlowGenerator(model, "reflow", num_threads=None)
    rng = np.random.default_rng(seed)
    starts = np.random.default_rng(seed + 17)  # --nominal-start-share: every other draw as without it
    rows, row_prompt = [], []  # each row's prompt (its --action-cfg scale)
    while len(rows) < n:
        k = rng.choice(len(embeddings), p=weights)
        e = embeddings[k]
        start = gen.nominal_history() if nominal_share > 0 and starts.random() < nominal_share else None
        seg = stream(gen, e, frames, seed=int(rng.integers(1 << 30)), history=start)
        for s in range(2, frames - 8, 8):
            h = Segment(seg.joint_pos[s - 2:s], seg.root_pos[s - 2:s], seg.root_quat_wxyz[s - 2:s], seg.fps)
            rows.append(gen.make_cond(h, e, clock=float(s - 2)))
            row_prompt.append(k)
    rows = rows[:n]
    cond = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
    cond["cfg"] = torch.tensor([list(cfg)], dtype=torch.float32).expand(n, 2).clone()
    if prompt_cfg is not None:
        cond["cfg"] = prompt_cfg[torch.as_tensor(row_prompt[:n])].clone()
    return cond


def screen_pairs(model: SafeFlowModel, cond: dict, z1: torch.Tensor, screen) -> torch.Tensor:
    """Boolean mask (N,) of the teacher samples to distil ("reflow on screened guided pairs").

    A sample is kept when its decoded 8 frames pass ``screen`` (a flowguard.KinematicScreen:
    joint position/velocity/acceleration limits and sphere self-collision, differences against
    the two executed history frames), or when the history itself already fails the screen: the
    teacher cannot always leave a collision within 8 frames, and dropping those rows would leave
    the student with no target exactly where recovery matters (measured: it then got worse).
    """
    from .features import decode

    keep = torch.zeros(len(z1), dtype=torch.bool)
    with torch.no_grad():
        for s in range(0, len(z1), 1024):
            c = {k: v[s:s + 1024] for k, v in cond.items()}
            fut = model.decode_latent(c["hist"], z1[s:s + 1024]) * model.feat_std + model.feat_mean
            q, _, _ = decode(fut, c["hist_rpy"][:, -1, 2], c["hist_root"][:, -1, :2])
            for i in range(len(q)):
                rep = screen.check(q[i].double().numpy(), 1.0 / 50.0, prev=c["hist_q"][i].double().numpy())
                hist = screen.check(c["hist_q"][i].double().numpy(), 1.0 / 50.0)
                keep[s + i] = bool(rep.ok) or not bool(hist.ok)
    return keep


def pair_skate(model: SafeFlowModel, skate, cond: dict, z1: torch.Tensor, batch: int = 2048) -> torch.Tensor:
    """(N,) foot skating (:class:`guidance.FootSkate`) of each teacher sample's decoded 8 frames."""
    out = []
    with torch.no_grad():
        for s in range(0, len(z1), batch):
            c = {k: v[s:s + batch] for k, v in cond.items()}
            out.append(skate(*decoded_frames(model.decode_latent(c["hist"], z1[s:s + batch]), c,
                                             model.feat_mean, model.feat_std)))
    return torch.cat(out)


def least_skating(skate_per_pair: torch.Tensor, pair_action: np.ndarray, share: float) -> torch.Tensor:
    """Boolean mask (N,): within each action, the ``share`` of its pairs that skate least (ties kept),
    so the filter selects the teacher's cleaner samples without changing the mix of actions."""
    keep = torch.zeros(len(skate_per_pair), dtype=torch.bool)
    for a in np.unique(pair_action):
        idx = torch.from_numpy(np.flatnonzero(pair_action == a))
        cut = torch.quantile(skate_per_pair[idx].double(), share).item()
        keep[idx] = skate_per_pair[idx].double() <= cut
    return keep


ONSET_TARGETS = ("teacher", "data", "agree", "lead", "lead-agree")
ONSET_AGREEMENT = 0.5  # "agree": the teacher's motion covers at least this share of the data's along it
ONSET_STILL = 0.05     # "agree": a data future that moves less than this (normalised units) is not judged


def kept_rows(drawn: dict, kept: dict, keys=("hist", "text")) -> torch.Tensor:
    """Boolean mask (N,) over the rows of ``drawn`` that ``kept`` holds, in order (a screen keeps
    the drawn rows' order, so one pass matches them; rows equal in ``keys`` are interchangeable).
    Raises ValueError when ``kept`` is not an ordered subset of ``drawn``."""
    a = torch.cat([drawn[k].flatten(1) for k in keys], 1)
    b = torch.cat([kept[k].flatten(1) for k in keys], 1)
    mask = torch.zeros(len(a), dtype=torch.bool)
    j = 0
    for i in range(len(a)):
        if j < len(b) and torch.equal(a[i], b[j]):
            mask[i] = True
            j += 1
    if j != len(b):
        raise ValueError(f"{len(b) - j} kept rows are not in the drawn conditions")
    return mask


def data_latents(model: SafeFlowModel, windows_n: torch.Tensor, batch: int = 4096) -> torch.Tensor:
    """The normalised VAE latents (N, D) of normalised (history + future) windows (N, 10, 56): the
    data's own future for each condition, the target a flow-matching pair would carry."""
    out = []
    with torch.no_grad():
        for s in range(0, len(windows_n), batch):
            out.append((model.vae.encode(windows_n[s:s + batch])[0] - model.z_mean) / model.z_std)
    return torch.cat(out)


def onset_motion(model: SafeFlowModel, hist_n: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(N, 27): how far the decoded future of latents ``z`` moves from the last history frame, in
    normalised features: joint angles and pelvis height at the last future frame minus the last
    history frame's, and the summed pelvis xy displacement and yaw change of the 8 frames."""
    with torch.no_grad():
        fut = model.decode_latent(hist_n, z)
    pose = torch.tensor([7, *range(10, 33)])
    moved = fut[:, -1, pose] - hist_n[:, -1, pose]
    return torch.cat([moved, fut[:, :, 4:7].sum(1)], 1)


def still_history(hist_n: torch.Tensor, tol: float = 1e-5) -> torch.Tensor:
    """Boolean mask (N,): the histories (N, 2, 56) whose two frames are one pose at rest (a synthetic
    onset's standing lead, where the text alone must start the action)."""
    return (hist_n[:, 1] - hist_n[:, 0]).abs().amax(1) <= tol


def onset_agreement(teacher: torch.Tensor, data: torch.Tensor, share: float = ONSET_AGREEMENT,
                    still: float = ONSET_STILL) -> torch.Tensor:
    """Boolean mask (N,): the onset pairs whose teacher motion (N, K) goes along the data's own
    motion (N, K) by at least ``share`` of its length (projection), or whose data future barely
    moves (norm < ``still``, nothing to judge). A teacher that stays standing where the clip starts
    its action fails; one that starts it, at its own pace and style, passes."""
    norm2 = (data ** 2).sum(1)
    along = (teacher * data).sum(1)
    return (norm2 < still ** 2) | (along >= share * norm2)


def onset_pairs(mode: str, model: SafeFlowModel, drawn: dict, z0, z1, cond: dict, pair_action: np.ndarray,
                windows_n: torch.Tensor, synthetic: np.ndarray, log=print, share: float = ONSET_AGREEMENT,
                actions=None) -> tuple:
    """The teacher pairs (z0, z1, cond, pair_action) with their synthetic-onset rows changed by ``mode``
    (:data:`ONSET_TARGETS`, ``train.py --onset-targets``): ``data``, their target is the data's own
    future (:func:`data_latents`) at the pair's noise; ``lead``, likewise for those whose history is
    the standing lead alone (:func:`still_history`), the teacher's sample elsewhere; ``agree``, only
    those whose teacher sample moves along the data's future by ``share`` of it
    (:func:`onset_agreement`) stay; ``lead-agree``, ``lead`` at the lead and ``agree`` on the rest.
    ``drawn``: the conditions before the screen, whose first ``len(windows_n)`` rows are the data
    windows ``windows_n`` (N, 10, 56), ``synthetic`` (N,) marking the synthetic onsets; ``cond`` holds
    the rows that passed the screen. ``actions``: change only these actions' onsets (None: all)."""
    if mode not in ONSET_TARGETS:
        raise ValueError(f"onset targets must be one of {ONSET_TARGETS}, not {mode!r}")
    if mode == "teacher":
        return z0, z1, cond, pair_action
    kept = kept_rows(drawn, cond)
    n_drawn = len(drawn["hist"])
    onset = torch.from_numpy(np.r_[np.asarray(synthetic, bool), np.zeros(n_drawn - len(windows_n), bool)])
    rows = torch.nonzero(onset & kept).squeeze(1)           # drawn rows that are kept synthetic onsets
    where = torch.cumsum(kept.long(), 0)[rows] - 1          # ... and their place among the kept pairs
    if actions is not None:
        mine = torch.from_numpy(np.isin(pair_action[where.numpy()], list(actions)))
        rows, where = rows[mine], where[mine]
    if len(rows) == 0:
        log("onset pairs: no synthetic onsets among the pairs to change")
        return z0, z1, cond, pair_action
    data = data_latents(model, windows_n[rows])
    agree = onset_agreement(onset_motion(model, cond["hist"][where], z1[where]),
                            onset_motion(model, cond["hist"][where], data), share=share)
    row_actions = pair_action[where.numpy()]
    per = {a: f"{float(agree[torch.from_numpy(row_actions == a)].float().mean()):.0%}" for a in np.unique(row_actions)}
    log(f"onset pairs: {len(rows)} synthetic onsets among {len(z0)} pairs; the teacher moves along the data's "
        f"future in {float(agree.float().mean()):.0%} (" + ", ".join(f"{a} {x}" for a, x in sorted(per.items())) + ")")
    replace = torch.ones(len(rows), dtype=torch.bool) if mode == "data" else torch.zeros(len(rows), dtype=torch.bool)
    if mode in ("lead", "lead-agree"):
        replace = still_history(cond["hist"][where])
    if replace.any():
        z1 = z1.clone()
        z1[where[replace]] = data[replace]
        log(f"onset pairs: {int(replace.sum())} targets replaced by the data's own future")
    if mode not in ("agree", "lead-agree"):
        return z0, z1, cond, pair_action
    keep = torch.ones(len(z0), dtype=torch.bool)
    keep[where[~agree & ~replace]] = False
    log(f"onset pairs: kept {int(keep.sum())}/{len(keep)} (dropped {int((~agree & ~replace).sum())} that do not start "
        "the action)")
    return z0[keep], z1[keep], {k: v[keep] for k, v in cond.items()}, pair_action[keep.numpy()]
