"""Train the reference SafeFlow model: VAE, then the velocity field, then physics-aware reflow.

    python -m examples.safeflow.train [--motions DIR] [--out DIR] [--quick]

Writes ``safeflow.pt`` (a plain state dict, loads with ``weights_only=True``) and
``loss_curves.png`` into ``--out`` (default: the shipped checkpoint folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .adversarial import Adversary, SegmentCritic
from .data import (FPS, STAND_PROMPTS, VAL_CLIPS, base_name, boost, default_motions_dir, load_clips, make_windows,
                   prompt_actions, prompt_bank, read_paraphrases, stand_pose, window_actions, with_mirrored)
from .distribution_matching import DistributionMatcher
from .ensemble import storage_state_dict
from .features import decode, euler_zyx_to_matrix
from .fk import G1Kinematics
from .flow import FlowEnsemble, condition_row, with_clock_lag
from .generator import SafeFlowModel
from .guidance import FootSkate, GuidanceConfig, PhysicsCost
from .reflow import (ONSET_AGREEMENT, ONSET_TARGETS, commanded_stand, flow_loss, hard_pair_weights, least_skating, onset_pairs,
                     pair_disagreement, pair_skate, reflow_loss, repeat_rows, rollout_conditions, screen_pairs,
                     teacher_pairs)
from .rollout_training import RolloutPool, chain_starts, vae_rollout_windows
from .text_keys import KEYS, PARAPHRASES, keep_unchanged_keys, key_table, with_keys
from .vae import vae_loss

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoint"


def _embed(prompts: list) -> np.ndarray:
    from flowguard.encoders import get_encoder

    return np.asarray(get_encoder("minilm").encode(list(prompts)), np.float32)


def _pick_prompts(pid: np.ndarray, rng) -> np.ndarray:
    """One prompt per window, uniformly among its (-1 padded) prompt ids."""
    n = (pid >= 0).sum(1)
    return pid[np.arange(len(pid)), (rng.random(len(pid)) * n).astype(int)]


def with_clock_input(ck: dict) -> SafeFlowModel:
    """The unclocked checkpoint ``ck`` (``config``, ``state_dict``) as a clocked model: every resumed weight,
    plus each field's clock MLP, whose last layer starts at zero, so the fields compute what they did until the
    clock input is trained (``--clock --continue-flow``)."""
    model = SafeFlowModel(**{**ck["config"], "clock": True})
    missing, unexpected = model.load_state_dict(ck["state_dict"], strict=False)
    if unexpected or any(".clock_mlp." not in k for k in missing):
        raise SystemExit(f"--clock --continue-flow: the checkpoint does not match its config "
                         f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model


def _per_action(items, known: set, option: str, want: str, parse) -> dict:
    """``ACTION=VALUE`` strings -> {action: parse(VALUE)}; a malformed item, an action the data does not have
    or a value ``parse`` refuses (returns None or raises ValueError) exits 2 with one line naming ``option``
    and ``want`` (a typo would otherwise act on nothing)."""
    out = {}
    for kv in items:
        action, sep, value = kv.partition("=")
        try:
            parsed = parse(value) if sep else None
        except ValueError:
            parsed = None
        if action not in known or parsed is None:
            print(f"error: {option} {kv!r}: want {want} and ACTION one of {sorted(known)}", file=sys.stderr)
            raise SystemExit(2)
        out[action] = parsed
    return out


def _boost_factors(items, known: set) -> dict:
    """``ACTION=FACTOR`` strings -> {action: factor}, every factor > 0 (``--distill-boost``)."""
    def factor(value: str):
        f = float(value)
        return f if f > 0 else None

    return _per_action(items, known, "--distill-boost", "ACTION=FACTOR with FACTOR > 0", factor)


def _action_cfgs(items, known: set) -> dict:
    """``ACTION=START,END`` strings -> {action: (start, end)}: the teacher's CFG scale for the distillation
    pairs of these data actions (their data windows and the student's rollouts of their prompts), both
    scales >= 1 (``--action-cfg``)."""
    def scale(value: str):
        s = tuple(float(x) for x in value.split(","))
        return s if len(s) == 2 and all(x >= 1.0 for x in s) else None

    return _per_action(items, known, "--action-cfg", "ACTION=START,END with both scales >= 1", scale)


def per_row_cfg(actions, default: tuple, by_action: dict) -> torch.Tensor:
    """(N, 2) CFG (start, end) per row: ``by_action[a]`` for a row whose action ``a`` has its own scale,
    ``default`` for the rest. ``actions`` (N,): one action per row, or a set of actions per row (a prompt
    labelling several data actions takes the largest start scale among them)."""
    rows = []
    for a in actions:
        own = [by_action[x] for x in ((a,) if isinstance(a, str) else a) if x in by_action]
        rows.append(max(own) if own else tuple(default))
    return torch.tensor(rows, dtype=torch.float32).reshape(len(rows), 2)


def foot_error(kin: G1Kinematics, fut_hat: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """(B,) mean squared distance, cm^2, between the soles of two unnormalised futures (B, 8, 56), each
    integrated from the same last history frame (yaw and xy 0): the VAE's joints and root deltas are
    reconstructed separately, and small errors in either put a planted foot somewhere else on every
    frame (the round-trip skating of the eighth round); the feet's own positions tie them together."""
    feet = [kin.link_index["left_ankle_roll_link"], kin.link_index["right_ankle_roll_link"]]
    B = fut.shape[0]
    zero_yaw, zero_xy = torch.zeros(B), torch.zeros(B, 2)
    out = []
    for f in (fut_hat, fut):
        q, root, rpy = decode(f, zero_yaw, zero_xy)
        _, p = kin(q, root, euler_zyx_to_matrix(rpy))
        out.append(p[:, :, feet])
    return (100.0 * (out[0] - out[1])).pow(2).sum(-1).mean((1, 2))


def history_frames(feat: torch.Tensor) -> tuple:
    """Executed-frame view (q, root, rpy) of unnormalised history features (B, 2, 56), yaw/xy from 0."""
    B = feat.shape[0]
    return decode(feat, torch.zeros(B), torch.zeros(B, 2))


_CACHE_KEYS = ("seed", "reflow_pairs", "cfg", "screen_pairs", "distill_boost", "distill_boost_scope", "rollout_pairs")
# settings added later: part of the key only when not at their default, so caches written before them still match
_LATER_CACHE_KEYS = {"unguided_teacher": False, "pair_noises": 1, "action_cfg": ()}


def _digest(tensors: dict) -> str:
    digest = hashlib.sha256()
    for k, v in sorted(tensors.items()):
        digest.update(k.encode())
        digest.update(v.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _cache_meta(args, model, gcfg, cond: dict) -> str:
    """What the data teacher pairs depend on: the conditions they are drawn for (data, prompts, CFG),
    the settings, the guidance and the teacher's weights."""
    meta = {k: getattr(args, k) for k in _CACHE_KEYS}
    meta.update(guidance=dataclasses.asdict(gcfg), flow=_digest(model.flow.state_dict()), cond=_digest(cond))
    for k, default in _LATER_CACHE_KEYS.items():
        value = getattr(args, k)
        if (tuple(value) if isinstance(value, list) else value) != default:  # "--action-cfg" alone: the default
            meta[k] = value
    return json.dumps(meta, sort_keys=True, default=list)


def _read_teacher_cache(args, model, gcfg, cond: dict, log):
    """(z0, z1, cond, pair_action) from ``--teacher-cache`` when it was written for these conditions
    and settings (the returned ``cond`` holds the rows that passed the screen)."""
    path = args.teacher_cache
    if path is None or not Path(path).exists():
        return None
    with np.load(path, allow_pickle=False) as f:
        if str(f["meta"]) != _cache_meta(args, model, gcfg, cond):
            log(f"teacher cache {path}: other settings, recomputing")
            return None
        cond = {k[5:]: torch.from_numpy(f[k]) for k in f.files if k.startswith("cond_")}
        log(f"teacher pairs read from {path}")
        return torch.from_numpy(f["z0"]), torch.from_numpy(f["z1"]), cond, f["pair_action"].astype(str)


def _write_teacher_cache(args, model, gcfg, drawn: dict, z0, z1, cond, pair_action) -> None:
    """Store the (screened) pairs; ``drawn`` are the conditions before the screen, the cache key."""
    if args.teacher_cache is None:
        return
    Path(args.teacher_cache).parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.teacher_cache, meta=np.array(_cache_meta(args, model, gcfg, drawn)), z0=z0.numpy(), z1=z1.numpy(),
             pair_action=np.asarray(pair_action, dtype=str), **{f"cond_{k}": v.contiguous().numpy() for k, v in cond.items()})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=CHECKPOINT_DIR)
    ap.add_argument("--quick", action="store_true", help="a few hundred steps per stage (smoke test)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 is faster on a busy machine)")
    ap.add_argument("--vae-steps", type=int, default=2500)
    ap.add_argument("--flow-steps", type=int, default=5000)
    ap.add_argument("--reflow-pairs", type=int, default=8192)
    ap.add_argument("--reflow-steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", type=Path, default=None,
                    help="a safeflow.pt whose VAE and flow are kept: only reflow is redone")
    ap.add_argument("--guidance-clamp", type=float, default=GuidanceConfig().clamp)
    ap.add_argument("--lam-col", type=float, default=GuidanceConfig().lam_col)
    ap.add_argument("--lam-sm", type=float, default=GuidanceConfig().lam_sm, help="teacher guidance: joint smoothness weight")
    ap.add_argument("--lam-stab", type=float, default=GuidanceConfig().lam_stab, help="teacher guidance: CoM stability weight")
    ap.add_argument("--lam-lim", type=float, default=GuidanceConfig().lam_lim, help="teacher guidance: joint position limit weight")
    ap.add_argument("--lim-margin", type=float, default=GuidanceConfig().lim_margin,
                    help="teacher guidance: the position barrier starts this far inside the limits, rad (not in the paper)")
    ap.add_argument("--lam-rate", type=float, default=GuidanceConfig().lam_rate,
                    help="teacher guidance: joint speed/acceleration limit barrier (not in the paper; 0 = off)")
    ap.add_argument("--col-buffer", type=float, default=GuidanceConfig().col_buffer,
                    help="extra clearance (m) of the guidance collision barrier beyond the sphere margin")
    ap.add_argument("--rollout-pairs", type=int, default=0,
                    help="extra teacher conditions from closed-loop rollouts of the resumed reflow student")
    ap.add_argument("--screen-pairs", action="store_true",
                    help="distil only teacher samples that pass flowguard.KinematicScreen (limits + spheres)")
    ap.add_argument("--legacy", action="store_true",
                    help="the first model's recipe: one text token, uniform windows, no synthetic stand, no history noise")
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--reflow-layers", type=int, default=None,
                    help="the NFE-1 student's depth (default: the flow's); deeper starts as the flow plus identity blocks")
    ap.add_argument("--synthetic-stand", type=int, default=6000, help="static stand windows added to the data")
    ap.add_argument("--hist-noise", type=float, default=0.3,
                    help="largest std of the history perturbation (normalised units) in VAE and flow training")
    ap.add_argument("--hist-drop", type=float, default=0.1, help="share of flow batches rows with the history dropped")
    ap.add_argument("--text-drop", type=float, default=0.1, help="share of rows with the null text (CFG)")
    ap.add_argument("--vae-foot-weight", type=float, default=0.0,
                    help="VAE: weight of the soles' position error (cm^2, train.foot_error) between the decoded and "
                         "the true future (0 = off, the shipped VAE)")
    ap.add_argument("--vae-beta", type=float, default=1e-3,
                    help="VAE: KL weight against the feature-mean reconstruction error (the paper leaves it open)")
    ap.add_argument("--vae-rollout-share", type=float, default=0.0,
                    help="VAE: share of each batch, from half-way, made of its own rollout windows (depth 1..--rollout-depth)")
    ap.add_argument("--root-weight", type=float, default=5.0, help="VAE reconstruction weight of the root delta features")
    ap.add_argument("--student-rollouts", type=int, default=4096,
                    help="teacher conditions from the student's own rollouts, added halfway through reflow")
    ap.add_argument("--still-weight", type=float, default=0.0,
                    help="reflow: weight of the decoded root motion (mm, mrad per frame, squared) on rows "
                         "commanded with a stand prompt (0 = off)")
    ap.add_argument("--still-joint-weight", type=float, default=0.0,
                    help="reflow: weight of the decoded joint motion (mrad per frame, squared) on the same rows: "
                         "with the root alone pinned the student stands on one foot (0 = off)")
    ap.add_argument("--student-cost", type=float, default=0.0,
                    help="reflow: weight of the teacher's physics cost on the student's own decoded one-step "
                         "sample (0 = off; the barrier-only cost is zero on safe segments)")
    ap.add_argument("--student-adv", type=float, default=0.0,
                    help="reflow: weight of a conditional critic's generator loss on the student's decoded one-step "
                         "samples against the teacher's (adversarial.py; 0 = off, the pair regression alone)")
    ap.add_argument("--adv-lr", type=float, default=2e-4, help="reflow: the critic's learning rate (--student-adv)")
    ap.add_argument("--adv-critic", choices=("spectral", "plain"), default="spectral",
                    help="reflow: the critic's layers spectrally normalised (1-Lipschitz, stable) or plain (stronger)")
    ap.add_argument("--student-dmd", type=float, default=0.0,
                    help="reflow: weight of the distribution-matching loss on the student's one-step samples: the "
                         "teacher's predicted end point against a field fitted online to the student's samples "
                         "(distribution_matching.py, DMD; 0 = off, the pair regression alone)")
    ap.add_argument("--dmd-lr", type=float, default=1e-4, help="reflow: the fake field's learning rate (--student-dmd)")
    ap.add_argument("--dmd-fake-steps", type=int, default=1,
                    help="reflow: fake-field updates per student step (--student-dmd)")
    ap.add_argument("--student-seed", type=int, default=None,
                    help="reflow: seed of the distillation alone (batch draws, critic, the student's DAgger rollouts), "
                         "with the teacher pairs of --seed unchanged: a second training run of one recipe on the same "
                         "pairs (default: --seed, the shipped recipe)")
    ap.add_argument("--student-skate", type=float, default=0.0,
                    help="reflow: weight of the foot skating (guidance.FootSkate: horizontal sole speed above "
                         "0.1 m/s while on the floor, squared) of the student's own decoded one-step sample (0 = off)")
    ap.add_argument("--skate-filter", type=float, default=1.0,
                    help="reflow: distil only this share of each action's data teacher pairs, those whose decoded "
                         "sample skates least (guidance.FootSkate; 1 = all)")
    ap.add_argument("--onset-targets", choices=ONSET_TARGETS, default="teacher",
                    help="reflow: what the synthetic-onset pairs (a standing history, an action's text) distil: the "
                         "guided teacher's samples ('teacher', the shipped recipe); the data's own future encoded "
                         "('data': the onset no longer hangs on the noise); or only the teacher samples that move "
                         "along the data's future ('agree', reflow.onset_agreement)")
    ap.add_argument("--onset-actions", nargs="+", default=None, metavar="ACTION",
                    help="--onset-targets: change only these training actions' onset pairs (default: every action's)")
    ap.add_argument("--onset-agreement", type=float, default=ONSET_AGREEMENT, metavar="SHARE",
                    help="--onset-targets agree: the share of the data's onset motion the teacher's sample must cover "
                         "along it to be distilled")
    ap.add_argument("--dagger-rounds", type=int, default=1,
                    help="reflow: rounds of --student-rollouts teacher-labelled student states; the distillation "
                         "steps are split into rounds + 1 equal phases, a round after each phase but the last")
    ap.add_argument("--teacher-cache", type=Path, default=None,
                    help="npz of the data teacher pairs: read when it matches this run's pair settings, else "
                         "written (saves the guided teacher's ~6 min per run)")
    ap.add_argument("--nominal-start-share", type=float, default=0.0,
                    help="share of the student's DAgger rollouts that start from the nominal pose (where the stand "
                         "fallback ends) instead of the data's standing pose (0: the shipped recipe)")
    ap.add_argument("--stand-rollout-share", type=float, default=0.3,
                    help="share of the student rollouts commanded with a stand prompt")
    ap.add_argument("--student-frames", type=int, default=500, help="frames per student rollout")
    ap.add_argument("--u0-frac", type=float, default=0.9,
                    help="share of reflow times at u = 0, the only time the NFE-1 student evaluates")
    ap.add_argument("--onset-per-clip", type=int, default=40,
                    help="synthetic onsets (standing pose -> blend -> the clip from a random frame) per clip")
    ap.add_argument("--onset-share", type=float, default=0.4, help="share of each action's draws from synthetic onsets")
    ap.add_argument("--late-onsets", type=int, default=0, metavar="N",
                    help="late starts per clip (data.late_onset_windows): the natural onset with the prompt clock "
                         "1-150 frames further on, so an action not yet begun at a running clock still begins; "
                         "needs a clocked field (0: none, the recipe so far; measured on the shipped flow: fewer squats)")
    ap.add_argument("--paraphrases", type=Path, default=PARAPHRASES,
                    help="extra phrasings per data action (TSV action, prompt); 'none' for the labels only")
    ap.add_argument("--text-keys", type=Path, default=KEYS,
                    help="more phrasings to read a prompt by, attached to the saved checkpoint (text_keys.py); 'none' for none")
    ap.add_argument("--text-tau", type=float, default=0.05,
                    help="temperature of the soft nearest-prompt reading of the text (0: the raw embedding)")
    ap.add_argument("--cfg", type=float, nargs=2, default=(5.0, 3.0), metavar=("START", "END"),
                    help="CFG scale of the teacher (and the flow/guided variants, stored in the checkpoint), u = 0 -> 1")
    ap.add_argument("--rollout-share", type=float, default=0.75,
                    help="flow: largest share of each batch from the model's own rollouts (ramped in over the "
                         "second half of the flow steps; 0 = ground-truth histories only)")
    ap.add_argument("--rollout-cfg", type=float, nargs=2, default=None, metavar=("START", "END"),
                    help="flow: CFG of the rollout-pool sampler (default --cfg; the shipped flow was trained with 5 3)")
    ap.add_argument("--rollout-depth", type=int, default=4, help="flow: most primitives sampled before the target one")
    ap.add_argument("--rollout-pool", type=int, default=2048, help="flow: rollout windows per pool refresh")
    ap.add_argument("--rollout-refresh", type=int, default=200, help="flow: steps between pool refreshes")
    ap.add_argument("--distill-boost", nargs="*", default=(), metavar="ACTION=FACTOR",
                    help="reflow: multiply the draw weight of these data actions' windows (teacher pairs) and of "
                         "their prompts (the student's own rollouts), e.g. single_foot_balance=4")
    ap.add_argument("--distill-boost-scope", choices=["both", "rollouts"], default="both",
                    help="where --distill-boost acts: teacher pairs and student rollouts, or the rollouts only")
    ap.add_argument("--action-cfg", nargs="*", default=(), metavar="ACTION=START,END",
                    help="reflow: the teacher's CFG scale for these data actions' distillation pairs (their windows "
                         "and the student's rollouts of their prompts) instead of --cfg, e.g. kick=5,3")
    ap.add_argument("--unguided-teacher", action="store_true",
                    help="reflow: teacher pairs from the CFG flow without the physics guidance term (the student "
                         "meets the physics cost through --student-cost only; the guided variant keeps its guidance)")
    ap.add_argument("--pair-noises", type=int, default=1,
                    help="reflow: teacher labels per drawn data condition, each under its own noise (the same "
                         "history and prompt K times: the pairs show the student how the teacher's end point depends "
                         "on the noise; --reflow-pairs labels in all). The student's own rollout states (DAgger) "
                         "keep one noise each: their diversity is what they are for")
    ap.add_argument("--student-member", type=int, default=0,
                    help="reflow from an ensemble teacher (ensemble.py): the member the student starts from")
    ap.add_argument("--student-init", choices=["flow", "resumed"], default="flow",
                    help="reflow: start the student from the flow's weights (default), or with --resume from the "
                         "resumed checkpoint's student (longer distillation)")
    ap.add_argument("--continue-flow", action="store_true",
                    help="with --resume: keep the VAE (and its normalisation) but train the resumed flow for "
                         "--flow-steps more steps (warm start), then the student as usual")
    ap.add_argument("--fresh-flow", action="store_true",
                    help="with --resume: keep the VAE and its statistics, train a new velocity field of --layers / "
                         "--d-model from scratch for --flow-steps (and the student from it)")
    ap.add_argument("--mirror", action="store_true",
                    help="add the left-right mirror image of every clip (prompts' sides swapped): twice the data "
                         "per action, left and right balanced")
    ap.add_argument("--d-model", type=int, default=128, help="velocity field width (new models / --fresh-flow)")
    ap.add_argument("--clock", action="store_true",
                    help="new fields (a new model or --fresh-flow) also read the prompt clock: frames since the "
                         "prompted action began (data.Windows.clock, up to data.CLOCK_CAP), so a one-shot action "
                         "can tell it has been done")
    ap.add_argument("--flow-lr", type=float, default=5e-4, help="flow: peak learning rate (one-cycle)")
    ap.add_argument("--clock-lag", type=int, default=0, metavar="FRAMES",
                    help="a clocked field's training rows read their clock up to FRAMES late (uniform whole frames, "
                         "flow.with_clock_lag): a slow onset the field has not begun by its clip time can still begin "
                         "(0: the clip's clock, the --clock recipe)")
    ap.add_argument("--flow-still-weight", type=float, default=0.0,
                    help="flow: the rows commanded \"stand\" (text kept, data and rollout-pool rows alike) also pay "
                         "the root motion of their decoded straight-path end point, as the student's --still-weight "
                         "(0: the shipped recipe)")
    ap.add_argument("--rollout-start", type=float, default=0.5,
                    help="flow: fraction of the flow steps after which rollout rows enter the batches")
    ap.add_argument("--dec-weight", type=float, default=1.0,
                    help="reflow: weight of the loss on the decoded future (features, root deltas weighted up)")
    ap.add_argument("--hard-pairs", type=float, default=0.0,
                    help="reflow: share of each batch drawn in proportion to the student's current one-step "
                         "disagreement with the teacher on that pair (0 = uniform draws, the shipped recipe)")
    ap.add_argument("--hard-measure", choices=["absolute", "relative"], default="relative",
                    help="reflow: --hard-pairs by the one-step error in latent units, or divided by the teacher's "
                         "own displacement |z1 - z0|^2 (the share of its path the student misses)")
    ap.add_argument("--hard-refresh", type=int, default=250,
                    help="reflow: batches between re-measurements of the per-pair disagreement (--hard-pairs)")
    args = ap.parse_args(argv)
    if args.dagger_rounds < 1 or not (args.still_weight >= 0 and args.still_joint_weight >= 0
                                      and args.flow_still_weight >= 0 and args.student_cost >= 0
                                      and args.student_skate >= 0 and args.student_adv >= 0 and args.adv_lr > 0
                                      and args.student_dmd >= 0 and args.dmd_lr > 0 and args.dmd_fake_steps >= 1):
        print("error: --dagger-rounds must be >= 1, --still-weight, --still-joint-weight, --flow-still-weight, "
              "--student-cost, --student-skate, "
              "--student-adv and --student-dmd >= 0, --adv-lr and --dmd-lr > 0, --dmd-fake-steps >= 1", file=sys.stderr)
        raise SystemExit(2)
    if not 0 <= args.nominal_start_share <= 1:
        print("error: --nominal-start-share must be in [0, 1]", file=sys.stderr)
        raise SystemExit(2)
    if args.pair_noises < 1 or args.reflow_pairs % args.pair_noises:
        print("error: --pair-noises must be >= 1 and divide --reflow-pairs", file=sys.stderr)
        raise SystemExit(2)
    if not (args.vae_foot_weight >= 0 and args.vae_beta > 0 and 0.0 <= args.vae_rollout_share < 1.0):
        print("error: --vae-foot-weight must be >= 0, --vae-beta > 0 and --vae-rollout-share in [0, 1)", file=sys.stderr)
        raise SystemExit(2)
    if not 0.0 < args.skate_filter <= 1.0:
        print("error: --skate-filter must be in (0, 1]", file=sys.stderr)
        raise SystemExit(2)
    if not 0.0 < args.onset_agreement <= 2.0:  # a share of the data's motion (overshoot allowed)
        print("error: --onset-agreement must be in (0, 2]", file=sys.stderr)
        raise SystemExit(2)
    if not 0.0 <= args.hard_pairs <= 1.0 or args.hard_refresh < 1:
        print("error: --hard-pairs must be in [0, 1] and --hard-refresh >= 1", file=sys.stderr)
        raise SystemExit(2)
    if (args.continue_flow or args.fresh_flow) and not args.resume:
        print("error: --continue-flow / --fresh-flow need --resume (a checkpoint whose VAE is kept)", file=sys.stderr)
        raise SystemExit(2)
    if args.continue_flow and args.fresh_flow:
        print("error: --continue-flow and --fresh-flow exclude each other", file=sys.stderr)
        raise SystemExit(2)
    if args.clock and args.legacy:
        print("error: --clock needs the AdaLN fields (not --legacy)", file=sys.stderr)
        raise SystemExit(2)
    if args.quick:
        args.vae_steps, args.flow_steps, args.reflow_pairs, args.reflow_steps = 300, 300, 512, 200
        args.student_rollouts = min(args.student_rollouts, 256)
    if args.legacy:
        args.synthetic_stand, args.hist_noise, args.hist_drop, args.root_weight = 0, 0.0, 0.0, 1.0
        args.student_rollouts, args.layers = 0, 3
        args.onset_per_clip, args.onset_share, args.text_tau, args.dec_weight = 0, 0.0, 0.0, 0.0
        args.rollout_share = 0.0
        args.paraphrases = Path("none")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t_start = time.time()
    log = lambda m: print(f"[{time.time() - t_start:6.0f} s] {m}", flush=True)

    ck = torch.load(args.resume, map_location="cpu", weights_only=True) if args.resume else None
    members = ck["config"].get("flow_members", 1) if ck is not None else 1
    if (args.continue_flow or args.fresh_flow) and members > 1:
        print("error: --continue-flow / --fresh-flow need a single-flow checkpoint (an ensemble's members are "
              "trained one by one, then assembled: python -m examples.safeflow.ensemble)", file=sys.stderr)
        raise SystemExit(2)
    if args.student_member and not 0 <= args.student_member < members:
        print(f"error: --student-member {args.student_member}: the teacher has {members} member(s)"
              + ("" if members > 1 else " (not an ensemble: see python -m examples.safeflow.ensemble)"), file=sys.stderr)
        raise SystemExit(2)
    if ck is not None and not args.mirror and ck.get("recipe", {}).get("mirror", False):
        args.mirror = True  # the resumed VAE, flow and prompt bank were trained on the mirrored data
    # --clock on a resumed unclocked field: a new field (--fresh-flow), or the resumed one given a clock input that
    # starts at zero and trained on (--continue-flow); a resumed field alone cannot read a clock it never learnt
    add_clock = bool(ck is not None and args.clock and args.continue_flow and not ck["config"].get("clock", False))
    if ck is not None and not args.fresh_flow and not add_clock:
        if args.clock and not ck["config"].get("clock", False):
            print("error: --clock trains new fields: with --resume, add --fresh-flow, or --continue-flow to give the "
                  "resumed field a clock (the resumed fields read no clock)", file=sys.stderr)
            raise SystemExit(2)
        args.clock = bool(ck["config"].get("clock", False))  # the resumed fields read the clock or do not
    if args.clock_lag < 0 or (args.clock_lag > 0 and not args.clock):
        print("error: --clock-lag must be >= 0 and needs a clocked field (--clock, or a resumed clocked checkpoint)",
              file=sys.stderr)
        raise SystemExit(2)
    if args.late_onsets < 0 or (args.late_onsets > 0 and not args.clock):
        print("error: --late-onsets must be >= 0 and needs a clocked field (--clock, or a resumed clocked checkpoint)",
              file=sys.stderr)
        raise SystemExit(2)
    if args.clock and args.student_adv > 0:  # a clocked run, new or resumed
        print("error: --student-adv cannot train a clocked student (its critic reads the embedding alone)", file=sys.stderr)
        raise SystemExit(2)
    kin = G1Kinematics()
    clips = load_clips(args.motions or default_motions_dir(), kin)
    if args.mirror:
        clips = with_mirrored(clips)
    known_actions = {c.action for c in clips}
    factors = _boost_factors(args.distill_boost, known_actions)  # before any training
    action_cfg = _action_cfgs(args.action_cfg, known_actions | {"stand"})
    unknown = sorted(set(args.onset_actions or ()) - known_actions)
    if unknown:
        print(f"error: --onset-actions: no training clips of {', '.join(unknown)}", file=sys.stderr)
        raise SystemExit(2)
    extra = read_paraphrases(args.paraphrases) if str(args.paraphrases) != "none" else None
    win = make_windows(clips, kin, synthetic_stand=args.synthetic_stand, seed=args.seed,
                       onset_per_clip=args.onset_per_clip, onset_share=args.onset_share, extra_prompts=extra,
                       late_onsets_per_clip=args.late_onsets)
    val_ids = [i for i, c in enumerate(clips) if base_name(c.name) in VAL_CLIPS]  # with their mirror images
    tr = ~np.isin(win.clip_ids, val_ids)
    log(f"{len(clips)} clips, {tr.sum()} train / {(~tr).sum()} val windows, {win.stand.sum()} stand "
        f"({args.synthetic_stand} synthetic), {win.onset.sum()} onset ({win.synthetic_onset.sum()} synthetic), "
        f"{len(win.prompts)} prompts")
    emb = torch.from_numpy(_embed(win.prompts))
    # per-window sampling weights (uniform over actions, onsets boosted) restricted to training
    w_tr = torch.from_numpy(win.weight[tr] if not args.legacy else np.ones(tr.sum()))
    draw = lambda n: torch.multinomial(w_tr, n, replacement=True)  # noqa: E731

    curves = {}
    model = SafeFlowModel(layers=args.layers, d_model=args.d_model, adaln=not args.legacy,
                          text_bank=len(win.prompts) if args.text_tau > 0 else 0, text_tau=args.text_tau or 0.05,
                          reflow_layers=args.reflow_layers, clock=args.clock)
    feat = torch.from_numpy(win.feat)
    ftr = feat[torch.from_numpy(tr)]
    if args.resume:
        if args.fresh_flow:  # the resumed VAE and statistics, a new field (its text buffers copied)
            old = SafeFlowModel(**ck["config"])
            old.load_state_dict(ck["state_dict"])
            model = SafeFlowModel(**{**ck["config"], "layers": args.layers, "d_model": args.d_model,
                                     "reflow_layers": args.reflow_layers, "clock": args.clock})
            model.vae.load_state_dict(old.vae.state_dict())
            for name in ("feat_mean", "feat_std", "z_mean", "z_std", "stand_pose"):
                getattr(model, name).copy_(getattr(old, name))
            for net in (model.flow, model.reflow):
                net.text_mean.copy_(old.flow.text_mean)
                for name in ("text_bank", "key_bank", "key_value"):  # the prompt bank and its retrieval keys
                    if getattr(net, name) is not None:
                        getattr(net, name).copy_(getattr(old.flow, name))
        elif add_clock:
            model = with_clock_input(ck)
            log("the resumed fields read the prompt clock from now on (a zero-started clock input)")
        else:
            model = SafeFlowModel(**ck["config"])
            model.load_state_dict(ck["state_dict"])
            if args.reflow_layers and args.reflow_layers != len(model.reflow.blocks):
                if args.student_init == "resumed":
                    raise SystemExit("--reflow-layers changes the student's depth: use --student-init flow")
                with torch.random.fork_rng():  # building it must not shift the draws that follow
                    deeper = SafeFlowModel(**{**model.config, "reflow_layers": args.reflow_layers})
                deeper.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("reflow.")},
                                       strict=False)
                model = deeper
        args.vae_steps = 0
        if not (args.continue_flow or args.fresh_flow):
            args.flow_steps = 0
        old = args.resume.parent / "loss_curves.json"
        if old.exists():  # keep the VAE and flow curves of the run being resumed
            with open(old) as fh:
                curves.update({k: (v["train"], [tuple(x) for x in v["val"]])
                               for k, v in json.load(fh).items() if k != "reflow"})
        log(f"resumed VAE and flow from {args.resume}" + (f"; the flow trains {args.flow_steps} more steps"
                                                              if args.continue_flow else "; a new flow" if args.fresh_flow else ""))
    else:
        model.feat_mean.copy_(ftr.reshape(-1, 56).mean(0))
        model.feat_std.copy_(ftr.reshape(-1, 56).std(0).clamp_min(1e-3))
        if not args.legacy:
            sp = stand_pose(clips)
            model.stand_pose.copy_(torch.tensor(np.r_[sp.joint_pos, sp.height, sp.roll, sp.pitch], dtype=torch.float32))
            for net in (model.flow, model.reflow):
                net.text_mean.copy_(emb.mean(0))
                if net.text_bank is not None:
                    net.text_bank.copy_(emb)
    mean, std = model.feat_mean, model.feat_std
    fn = (feat - mean) / std
    fn_tr, fn_va = fn[torch.from_numpy(tr)], fn[torch.from_numpy(~tr)]
    pid_tr = win.prompt_ids[tr]
    # the windows' prompt clocks, for clocked fields (None: the condition row is the embedding alone)
    clock_all = torch.from_numpy(win.clock).float() if args.clock else None
    clock_tr = clock_all[torch.from_numpy(tr)] if args.clock else None
    clock_va = clock_all[torch.from_numpy(~tr)] if args.clock else None

    # the prompts the stand windows carry (--flow-still-weight, --still-weight: their embeddings; the student's
    # stand rollouts)
    stand_ids = np.unique(win.prompt_ids[win.stand])
    stand_ids = stand_ids[stand_ids >= 0]
    stand_emb = emb[torch.from_numpy(stand_ids)]

    def condition(text: torch.Tensor, clocks: torch.Tensor | None, rows) -> torch.Tensor:
        """Condition rows of prompt embeddings ``text`` for the windows ``rows`` of ``clocks``."""
        return condition_row(text, None if clocks is None else clocks[rows])

    # ---- VAE -----------------------------------------------------------------------------
    vae = model.vae
    opt = torch.optim.AdamW(vae.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3, total_steps=max(args.vae_steps, 1), pct_start=0.05)
    beta = args.vae_beta
    # root deltas (yaw, x, y) integrate into the path: their errors become drift, so weigh them up
    fw = torch.ones(56)
    fw[4:7] = args.root_weight
    fw = fw / fw.mean()
    hist_l, val_l = [], []
    noise_scale = torch.ones(56)
    noise_scale[8:10] = 0.0  # contacts stay binary

    def perturb(hist: torch.Tensor) -> torch.Tensor:
        """Half the rows get history noise of a random scale in [0, hist_noise] (normalised units):
        streamed histories are the model's own output, never exactly a training frame; with the
        true future as target the model learns to steer back (DART's re-encoded rollout target)."""
        B = hist.shape[0]
        sc = args.hist_noise * torch.rand(B, 1, 1) * (torch.rand(B, 1, 1) < 0.5)
        return hist + sc * torch.randn_like(hist) * noise_scale

    # chains of consecutive real primitives among the training windows: the VAE's and the flow's rollout training
    train_chains = ({d: chain_starts(win, tr, d) for d in range(1, args.rollout_depth + 1)}
                    if args.vae_rollout_share > 0 or (args.rollout_share > 0 and args.flow_steps > 0) else {})
    for step in range(args.vae_steps):
        idx = draw(args.batch)
        w = fn_tr[idx].clone()
        w[:, :2] = perturb(w[:, :2])
        if args.vae_rollout_share > 0 and step >= args.vae_steps // 2:  # a share of the batch: its own rollouts
            k = int(round(args.vae_rollout_share * args.batch))
            depth = int(rng.integers(1, args.rollout_depth + 1))
            rows = rng.choice(train_chains[depth], size=k)
            w[:k] = vae_rollout_windows(vae, fn, rows, depth, kin, FPS, mean, std)
        loss, rec, kl, dec = vae_loss(vae, w, fw, beta)
        if args.vae_foot_weight > 0:
            loss = loss + args.vae_foot_weight * foot_error(kin, dec * std + mean, w[:, 2:] * std + mean).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        hist_l.append(rec.item())
        if step % 500 == 0 or step == args.vae_steps - 1:
            with torch.no_grad():
                mu_v, _ = vae.encode(fn_va)
                vr = ((vae.decode(fn_va[:, :2], mu_v) - fn_va[:, 2:]) ** 2).mean().item()
            val_l.append((step, vr))
            log(f"vae {step}: rec {np.mean(hist_l[-100:]):.4f} kl {kl.item():.1f} val rec {vr:.4f}")
    if hist_l:
        curves["vae"] = (hist_l, val_l)
    with torch.no_grad():
        mu_all = torch.cat([vae.encode(fn[i:i + 4096])[0] for i in range(0, len(fn), 4096)])
        if not args.resume:
            model.z_mean.copy_(mu_all[torch.from_numpy(tr)].mean(0))
            model.z_std.copy_(mu_all[torch.from_numpy(tr)].std(0).clamp_min(1e-3))
    zn = (mu_all - model.z_mean) / model.z_std
    zn_va = zn[torch.from_numpy(~tr)]
    pid_va = win.prompt_ids[~tr]

    # ---- velocity field --------------------------------------------------------------------
    def flow_train(net, steps, lr, sample_batch, name):
        if steps <= 0:
            return
        opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps, pct_start=0.05)
        hl, vl = [], []
        for step in range(steps):
            loss = sample_batch()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            sched.step()
            hl.append(loss.item())
            if step % 1000 == 0 or step == steps - 1:
                vl.append((step, val_loss(net)))
                log(f"{name} {step}: loss {np.mean(hl[-100:]):.4f} val {vl[-1][1]:.4f}")
        curves[name] = (hl, vl)

    def rf_loss(net, z1, hist, text, mask, hist_mask=None, still=None):
        return flow_loss(net, z1, hist, text, mask, hist_mask, still=still, still_weight=args.flow_still_weight,
                         decoder=model)

    vgen = torch.Generator().manual_seed(1)
    vidx = torch.randint(len(zn_va), (1024,), generator=vgen)
    vtext = condition(emb[_pick_prompts(pid_va[vidx.numpy()], np.random.default_rng(1))], clock_va, vidx)

    def val_loss(net):
        with torch.no_grad():
            torch.manual_seed(123)
            return rf_loss(net, zn_va[vidx], fn_va[vidx, :2], vtext, None).item()

    def flow_batch():
        idx = draw(args.batch)
        text = condition(emb[_pick_prompts(pid_tr[idx.numpy()], rng)], clock_tr, idx)
        mask = torch.rand(args.batch) > args.text_drop  # condition dropout for classifier-free guidance
        w = fn_tr[idx].clone()
        # perturbed history (also breaks the shortcut of two exact frames identifying the clip,
        # and so its label, without the text); the target latent is re-encoded from
        # (perturbed history, true future), so the sample steers back to the data
        w[:, :2] = perturb(w[:, :2])
        n_roll = rollout_rows()
        if n_roll:
            # the model's own histories with the clip's true next future (DART's rollout target)
            rw, rt = rollout_state["pool"]
            j = torch.randint(len(rw), (n_roll,))
            w[-n_roll:], text[-n_roll:] = rw[j], rt[j]
        if args.clock_lag > 0:
            text = with_clock_lag(text, args.clock_lag, lag_stream)
        with torch.no_grad():
            z1 = (vae.encode(w)[0] - model.z_mean) / model.z_std
        hmask = torch.rand(args.batch) > args.hist_drop
        if n_roll:
            hmask[-n_roll:] = True
        rollout_state["step"] += 1
        still = commanded_stand(model.flow, text, stand_emb) & mask & hmask if args.flow_still_weight > 0 else None
        return rf_loss(model.flow, z1, w[:, :2], text, mask, hmask, still)

    rollout_state = {"step": 0, "pool": None}
    lag_stream = torch.Generator().manual_seed(args.seed + 13)  # --clock-lag: its own draws
    pool = None
    if args.rollout_share > 0 and args.flow_steps > 0:
        pool = RolloutPool(model, kin, fn, win.prompt_ids, emb, train_chains, win.weight, fps=50.0,
                            cfg=tuple(args.rollout_cfg or args.cfg), clock=clock_all)
        log("rollout chains: " + ", ".join(f"depth {d}: {len(v)}" for d, v in train_chains.items()))

    def rollout_rows() -> int:
        """Rows of this batch taken from the rollout pool: 0 in the first half, then ramped to the share."""
        if pool is None:
            return 0
        step, half = rollout_state["step"], int(args.flow_steps * args.rollout_start)
        if step < half:
            return 0
        if rollout_state["pool"] is None or (step - half) % args.rollout_refresh == 0:
            model.flow.eval()
            rw, rt, _ = pool.generate(args.rollout_pool, rng, _pick_prompts)
            model.flow.train()
            rollout_state["pool"] = (rw, rt)
            if (step - half) % (10 * args.rollout_refresh) == 0:
                log(f"  rollout pool refreshed at flow step {step}")
        ramp = min(1.0, (step - half + 1) / max(1, (args.flow_steps - half) // 2))
        return int(round(args.batch * args.rollout_share * ramp))

    flow_train(model.flow, args.flow_steps, args.flow_lr, flow_batch, "flow_continued" if args.continue_flow else "flow")

    # ---- physics-aware reflow --------------------------------------------------------------
    model.eval()
    gcfg = GuidanceConfig(clamp=args.guidance_clamp, lam_col=args.lam_col, col_buffer=args.col_buffer,
                          lam_sm=args.lam_sm, lam_stab=args.lam_stab, lam_rate=args.lam_rate,
                          lam_lim=args.lam_lim, lim_margin=args.lim_margin)
    cost = PhysicsCost(kin, gcfg)
    skate = FootSkate(kin) if args.student_skate > 0 else None
    n_conditions = args.reflow_pairs // args.pair_noises  # each labelled under --pair-noises noises
    if factors and args.distill_boost_scope == "both":  # the actions the student loses (diagnose_fidelity.py)
        w_rf = w_tr * torch.from_numpy(boost(window_actions(win, clips)[tr], factors))
        idx = torch.multinomial(w_rf, n_conditions, replacement=True)
        log(f"distillation boost {factors}")
    else:
        idx = draw(n_conditions)
    hq, hr, hrpy = history_frames(feat[torch.from_numpy(tr)][idx, :2])
    cond = {
        "hist": fn_tr[idx, :2], "text": condition(emb[_pick_prompts(pid_tr[idx.numpy()], rng)], clock_tr, idx),
        "cfg": torch.tensor([list(args.cfg)]).expand(len(idx), 2),
        "hist_q": hq, "hist_root": hr, "hist_rpy": hrpy,
    }
    if args.pair_noises > 1:  # each drawn condition (history and phrasing) labelled under K noises
        cond, idx = repeat_rows(cond, args.pair_noises), idx.repeat_interleave(args.pair_noises)
        log(f"{n_conditions} teacher conditions x {args.pair_noises} noises")
    for p in model.parameters():
        p.requires_grad_(False)
    if args.rollout_pairs > 0:
        if not args.resume:
            raise SystemExit("--rollout-pairs needs --resume (a trained reflow student to roll out)")
        rc = rollout_conditions(model, emb.numpy(), args.rollout_pairs, seed=args.seed, cfg=tuple(args.cfg))
        rc["hist_root"] = rc["hist_root"] - torch.cat([rc["hist_root"][:, -1:, :2], torch.zeros(len(rc["hist"]), 1, 1)], 2)
        cond = {k: torch.cat([cond[k], rc[k]]) for k in cond}
        log(f"{args.rollout_pairs} teacher conditions from reflow-student rollouts")
    # each data pair's action, to report where the student disagrees with its teacher (--hard-pairs)
    pair_action = np.r_[window_actions(win, clips)[tr][idx.numpy()], np.full(len(cond["hist"]) - len(idx), "rollout")]
    if action_cfg:  # these actions' data pairs labelled at their own CFG scale (--action-cfg)
        cond["cfg"] = per_row_cfg(pair_action, tuple(args.cfg), action_cfg)
        log("teacher CFG per action: " + ", ".join(f"{a} {s[0]:g} -> {s[1]:g}" for a, s in sorted(action_cfg.items()))
            + f" ({int(np.isin(pair_action, list(action_cfg)).sum())} data pairs), "
            f"the rest {args.cfg[0]:g} -> {args.cfg[1]:g}")
    from flowguard.kinematic import KinematicScreen

    drawn = dict(cond)
    cached = _read_teacher_cache(args, model, gcfg, drawn, log)
    if cached is not None:
        z0, z1, cond, pair_action = cached
    else:
        z0, z1 = teacher_pairs(model, cost, cond, gcfg, log=log, guided=not args.unguided_teacher)
        if args.screen_pairs:
            keep = screen_pairs(model, cond, z1, KinematicScreen.for_g1())
            log(f"screened pairs: kept {int(keep.sum())}/{len(keep)} that pass KinematicScreen")
            z0, z1 = z0[keep], z1[keep]
            cond = {k: v[keep] for k, v in cond.items()}
            pair_action = pair_action[keep.numpy()]
        _write_teacher_cache(args, model, gcfg, drawn, z0, z1, cond, pair_action)
    if args.onset_targets != "teacher":
        z0, z1, cond, pair_action = onset_pairs(args.onset_targets, model, drawn, z0, z1, cond, pair_action,
                                                fn_tr[idx], win.synthetic_onset[tr][idx.numpy()], log,
                                                share=args.onset_agreement, actions=args.onset_actions)
    if args.skate_filter < 1.0:
        keep = least_skating(pair_skate(model, FootSkate(kin), cond, z1), pair_action, args.skate_filter)
        log(f"skate filter: kept {int(keep.sum())}/{len(keep)} teacher pairs (the {args.skate_filter:.0%} of each "
            f"action's that skate least)")
        z0, z1, pair_action = z0[keep], z1[keep], pair_action[keep.numpy()]
        cond = {k: v[keep] for k, v in cond.items()}
    for p in model.parameters():
        p.requires_grad_(True)
    model.train()
    # the teacher's field the student starts from: with an ensemble teacher, one of its members (--student-member)
    start = model.flow.members[args.student_member] if isinstance(model.flow, FlowEnsemble) else model.flow
    if args.student_init == "flow" or not args.resume:
        if len(model.reflow.blocks) == len(start.blocks):
            model.reflow.load_state_dict(start.state_dict())
        else:  # a deeper student: the flow plus identity blocks
            model.reflow.load_from_shallower(start.state_dict())
    else:
        log("reflow: the resumed checkpoint's student is trained on (warm start)")
    for p in model.vae.parameters():  # the decoded-future loss reads the VAE, it does not train it
        p.requires_grad_(False)
    pairs = {"z0": z0, "z1": z1, **cond}
    student_seed = args.seed if args.student_seed is None else args.student_seed
    if args.student_seed is not None:
        torch.manual_seed(student_seed)
    adversary = None
    if args.student_adv > 0:
        with torch.random.fork_rng():  # the critic's weights from their own stream: batches as without it
            torch.manual_seed(student_seed + 7)
            adversary = Adversary(SegmentCritic(spectral=args.adv_critic == "spectral"), args.adv_lr)
    matcher = None
    if args.student_dmd > 0:  # the fake field starts as the teacher (DMD2): the field the student starts from
        matcher = DistributionMatcher(model.flow, start, cfg=tuple(args.cfg), lr=args.dmd_lr,
                                      fake_steps=args.dmd_fake_steps)
    draws = {"w": None, "age": 0}  # --hard-pairs: draw weights, batches since they were measured

    still_terms = args.still_weight > 0 or args.still_joint_weight > 0  # the stand rows' root and joint terms

    def reflow_batch():
        if args.hard_pairs > 0:
            # prioritised distillation: the pairs the student does not yet copy get drawn more,
            # re-measured as the student learns (measured: mostly dance and crawl, the rollouts
            # that carry the student's position-limit violations)
            if draws["w"] is None or len(draws["w"]) != len(pairs["z0"]) or draws["age"] >= args.hard_refresh:
                was_training = model.reflow.training
                model.reflow.eval()
                err = pair_disagreement(model.reflow, pairs, relative=args.hard_measure == "relative")
                model.reflow.train(was_training)
                draws["w"], draws["age"] = hard_pair_weights(err, args.hard_pairs), 0
                log(f"  pair disagreement: mean {float(err.mean()):.4f}, 90th pct {float(err.quantile(0.9)):.4f}")
                if len(err) == len(pair_action):  # the data (and --rollout-pairs) pairs, per action
                    both = {m: pair_disagreement(model.reflow, pairs, relative=m == "relative")
                            for m in ("absolute", "relative")}
                    for name, e in both.items():
                        per = {a: float(e[torch.from_numpy(pair_action == a)].mean()) for a in np.unique(pair_action)}
                        log(f"  {name} per action: " + ", ".join(f"{a} {x:.3f}" for a, x in sorted(per.items(), key=lambda x: -x[1])))
            draws["age"] += 1
            i = torch.multinomial(draws["w"], args.batch, replacement=True)
        else:
            i = torch.randint(len(pairs["z0"]), (args.batch,))
        still = None
        if still_terms:
            if draws.get("still") is None or len(draws["still"]) != len(pairs["z0"]):
                draws["still"] = commanded_stand(model.reflow, pairs["text"], stand_emb)
                log(f"  stand-commanded pairs: {int(draws['still'].sum())}/{len(pairs['z0'])}")
            still = draws["still"][i]
        decoded = (args.dec_weight > 0 or still_terms or args.student_cost > 0 or args.student_skate > 0
                   or adversary is not None)
        loss = reflow_loss(model.reflow, pairs["z0"][i], pairs["z1"][i], pairs["hist"][i], pairs["text"][i],
                           u0_frac=args.u0_frac, decoder=model if decoded else None,
                           dec_weight=args.dec_weight, feat_weight=fw, still_mask=still, still_weight=args.still_weight,
                           still_joint_weight=args.still_joint_weight,
                           cost=cost, cost_weight=args.student_cost,
                           skate=skate, skate_weight=args.student_skate,
                           adversary=adversary, adv_weight=args.student_adv,
                           matcher=matcher, dmd_weight=args.student_dmd,
                           cost_cond={k: pairs[k][i] for k in ("hist", "hist_q", "hist_root", "hist_rpy")}
                           if args.student_cost > 0 or args.student_skate > 0 else None)
        if adversary is not None:
            draws["batches"] = draws.get("batches", 0) + 1
            if draws["batches"] % 500 == 1:
                log(f"  critic loss {adversary.last['critic']:.3f}, student adversarial loss {adversary.last['student']:.3f}")
        if matcher is not None:
            draws["dmd_batches"] = draws.get("dmd_batches", 0) + 1
            if draws["dmd_batches"] % 250 == 1:
                log(f"  fake-field loss {matcher.last['fake']:.4f}, student distribution-matching loss {matcher.last['student']:.4f}")
        return loss

    if args.student_rollouts > 0:
        # DAgger-style against exposure bias: after each phase but the last, the guided teacher
        # also labels the states the current student's own streamed rollouts visit
        ids = np.unique(pid_tr[pid_tr >= 0])
        train_emb = emb[torch.from_numpy(ids)].numpy()
        # the stand prompts get a fixed share: "stand" is the fallback, and the student's small
        # per-step bias integrates into root drift exactly on those long still rollouts
        stand = np.isin(ids, stand_ids)
        move = np.where(stand, 0.0, 1.0)
        labels = prompt_actions(win, clips) if factors or action_cfg else {}
        ids_actions = [labels.get(int(i), {"stand"}) for i in ids]  # the data actions each prompt labels
        if factors:
            move = move * np.array([max(factors.get(a, 1.0) for a in acts) for acts in ids_actions])
        pw = np.where(stand, args.stand_rollout_share / stand.sum(), (1 - args.stand_rollout_share) * move / move.sum())
        # each training prompt's teacher CFG, by the data actions it labels (--action-cfg)
        rollout_cfg = per_row_cfg(ids_actions, tuple(args.cfg), action_cfg) if action_cfg else None
        rounds = args.dagger_rounds
        phase = args.reflow_steps // (rounds + 1)
        flow_train(model.reflow, phase, 2e-4, reflow_batch, "reflow")
        for r in range(rounds):
            for p in model.parameters():
                p.requires_grad_(False)
            model.eval()
            # round 0 keeps the seeds of the single-round recipe, so --dagger-rounds 1 is that recipe
            rc = rollout_conditions(model, train_emb, args.student_rollouts, frames=args.student_frames,
                                    seed=student_seed + 1000 * r, cfg=tuple(args.cfg), weights=pw / pw.sum(),
                                    nominal_share=args.nominal_start_share, prompt_cfg=rollout_cfg)
            rc["hist_root"] = rc["hist_root"] - torch.cat([rc["hist_root"][:, -1:, :2], torch.zeros(len(rc["hist"]), 1, 1)], 2)
            rz0, rz1 = teacher_pairs(model, cost, rc, gcfg, seed=student_seed + 1 + 1000 * r, log=log,
                                     guided=not args.unguided_teacher)
            if args.screen_pairs:
                keep = screen_pairs(model, rc, rz1, KinematicScreen.for_g1())
                rz0, rz1, rc = rz0[keep], rz1[keep], {k: v[keep] for k, v in rc.items()}
            pairs = {k: torch.cat([pairs[k], v]) for k, v in {"z0": rz0, "z1": rz1, **rc}.items() if k in pairs}
            own = "" if rollout_cfg is None else \
                f" ({int((rc['cfg'] != torch.tensor(list(args.cfg))).any(1).sum())} at their action's own CFG)"
            log(f"DAgger round {r + 1}/{rounds}: {len(rz0)} teacher pairs from the student's own rollouts{own}")
            for p in model.reflow.parameters():
                p.requires_grad_(True)
            model.train()
            steps = phase if r < rounds - 1 else args.reflow_steps - phase * rounds
            flow_train(model.reflow, steps, 1e-4, reflow_batch, "reflow2" if rounds == 1 else f"reflow{r + 2}")
    else:
        flow_train(model.reflow, args.reflow_steps, 2e-4, reflow_batch, "reflow")

    # ---- save ------------------------------------------------------------------------------
    args.out.mkdir(parents=True, exist_ok=True)
    sd = storage_state_dict({k: v.detach().clone().contiguous() for k, v in model.state_dict().items()})
    saved = {"state_dict": sd, "config": model.config, "prompts": win.prompts,
                "val_clips": list(VAL_CLIPS), "stand_prompts": list(STAND_PROMPTS),
                "train_seconds": time.time() - t_start,
                "cfg": list(args.cfg), "guidance_clamp": args.guidance_clamp, "lam_col": args.lam_col, "col_buffer": args.col_buffer,
                "guidance": dataclasses.asdict(gcfg),
                "rollout_pairs": args.rollout_pairs, "screen_pairs": bool(args.screen_pairs),
                "recipe": {k: getattr(args, k) for k in ("legacy", "layers", "synthetic_stand", "hist_noise", "hist_drop",
                                                          "text_drop", "root_weight", "vae_foot_weight", "vae_beta", "vae_rollout_share", "student_rollouts", "stand_rollout_share",
                                                          "student_frames", "dagger_rounds", "still_weight", "still_joint_weight", "flow_still_weight", "clock_lag", "late_onsets", "nominal_start_share", "student_cost", "student_skate", "skate_filter", "u0_frac", "vae_steps", "onset_per_clip", "onset_share", "onset_targets", "onset_agreement", "onset_actions",
                                                          "text_tau", "dec_weight", "rollout_share", "rollout_depth",
                                                          "flow_steps", "reflow_pairs", "reflow_steps", "distill_boost",
                                                          "distill_boost_scope", "student_init", "hard_pairs", "hard_measure", "hard_refresh",
                                                          "continue_flow", "fresh_flow", "flow_lr", "rollout_start", "mirror",
                                                          "rollout_cfg", "reflow_layers", "student_member", "unguided_teacher",
                                                          "pair_noises", "student_adv", "adv_lr", "adv_critic", "student_seed",
                                                          "student_dmd", "dmd_lr", "dmd_fake_steps", "clock", "action_cfg")}}
    saved["recipe"]["text_keys"] = str(args.text_keys)
    if str(args.text_keys) != "none" and model.reflow.text_bank is not None:  # the bank every field shares
        phrasings = read_paraphrases(args.text_keys)
        keys, values = key_table(prompt_bank(clips, extra), model.reflow.text_bank.numpy(), phrasings,
                                 _embed([p for ps in phrasings.values() for p in ps]))
        keys, values = keep_unchanged_keys(model.reflow, keys, values)  # a resumed run keeps its teacher's bits
        saved = with_keys(saved, keys, values)
        log(f"{len(keys) - len(win.prompts)} retrieval keys from {args.text_keys}")
    torch.save(saved, args.out / "safeflow.pt")
    with open(args.out / "loss_curves.json", "w") as fh:
        json.dump({k: {"train": [float(f"{x:.4g}") for x in v[0]], "val": v[1]} for k, v in curves.items()}, fh)
    try:
        from .paper_plots import plot_safeflow_loss_curves

        plot_safeflow_loss_curves(curves, args.out / "loss_curves.png")
    except ImportError as exc:
        log(f"no loss-curve PNG ({exc})")
    log(f"saved {args.out / 'safeflow.pt'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
