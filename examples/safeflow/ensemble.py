"""Assemble a teacher ensemble: several flows trained on one VAE, averaged in velocity.

    python -m examples.safeflow.ensemble --members A/safeflow.pt B/safeflow.pt ... --out DIR/safeflow.pt

Each member is a ``safeflow.pt`` written by ``train.py --resume VAE.pt --fresh-flow --seed S`` (the
same VAE, statistics, prompt bank and field shape; only the flow's training seed differs). The
result's ``flow`` is :class:`~examples.safeflow.flow.FlowEnsemble` over the members' flows (the
``flow`` and ``guided`` variants, and the teacher of a later ``train.py --resume`` distillation);
its ``reflow`` is the first member's student until it is re-distilled from the ensemble.

The members' parameters are stored in half precision (rounded once, here, so the teacher that
labels the distillation pairs is exactly the stored one): four fields at full precision would
take the checkpoint past its 20 MB budget. Their text buffers (prompt bank, keys) stay float32.

Everything else (CFG, the stored physics-guidance weights, the recipe) is the first member's. Members trained
with ``train.py``'s default guidance carry the paper's cost (smoothness and CoM stability on every segment), under
which the guided variant drifts on "stand" (0.5 m in 10 s, measured: examples/safeflow/README.md, tenth round);
the distillation run stores the guidance its teacher actually used (its ``--lam-*``), so judge the guided variant
on the distilled checkpoint, not on the raw assembly.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import Callable

import torch

from flowguard.errors import CalibrationFileError

__all__ = ["assemble", "check_same_model", "field_prefixes", "members_main", "prefix_digest", "storage_state_dict", "SHARED_PREFIXES"]

# what every member must share bit for bit: the latent space, its normalisation, the standing
# pose and the flow's text pathway (the ensemble reads the prompt through the first member)
SHARED_PREFIXES = ("vae.", "feat_mean", "feat_std", "z_mean", "z_std", "stand_pose",
                   "flow.text_mean", "flow.text_bank", "flow.key_bank", "flow.key_value")
_MEMBER = "flow.members."


def field_prefixes(config: dict) -> list[str]:
    """The state-dict prefixes of a checkpoint's teacher field(s): ``flow``, or one per member."""
    members = int(config.get("flow_members", 1))
    return ["flow"] if members == 1 else [f"{_MEMBER}{i}" for i in range(members)]


def prefix_digest(sd: dict, prefix: str) -> str:
    """16 hex digits of sha256 over the float32 values of ``sd``'s tensors under ``prefix``, in key order
    (which field a checkpoint carries: ``flow.`` for a teacher, ``reflow.`` for a student)."""
    flat = torch.cat([v.detach().cpu().flatten().float() for k, v in sorted(sd.items()) if k.startswith(prefix)])
    return hashlib.sha256(flat.contiguous().numpy().tobytes()).hexdigest()[:16]


def storage_state_dict(sd: dict) -> dict:
    """``sd`` with the ensemble members' parameters in half precision (buffers untouched)."""
    buffers = ("text_mean", "text_bank", "key_bank", "key_value")
    return {k: (v.half() if k.startswith(_MEMBER) and v.is_floating_point() and not k.endswith(buffers) else v)
            for k, v in sd.items()}


def check_same_model(i: int, ck: dict, first: dict) -> None:
    """Raise :class:`CalibrationFileError` unless member ``i`` has member 0's model config and prompt list."""
    if ck["config"] != first["config"]:
        raise CalibrationFileError(f"member {i} has another model config: {ck['config']} vs {first['config']}")
    if list(ck.get("prompts", ())) != list(first.get("prompts", ())):
        raise CalibrationFileError(f"member {i} was trained on other prompts")


def assemble(members: list[dict]) -> dict:
    """A checkpoint dict whose flow is the ensemble of the members' flows.

    Raises:
        CalibrationFileError: fewer than two members, a member that is itself an ensemble, or
            members that differ in config, prompts or any shared tensor (:data:`SHARED_PREFIXES`).
    """
    if len(members) < 2:
        raise CalibrationFileError("an ensemble needs at least two member checkpoints")
    first = members[0]
    for i, ck in enumerate(members):
        if ck["config"].get("flow_members", 1) != 1:
            raise CalibrationFileError(f"member {i} is already an ensemble")
        check_same_model(i, ck, first)
        for k, v in first["state_dict"].items():
            if k.startswith(SHARED_PREFIXES) and not torch.equal(ck["state_dict"][k], v):
                raise CalibrationFileError(f"member {i} differs from member 0 in {k}: not trained on the same VAE")
    sd = {k: v for k, v in first["state_dict"].items() if not k.startswith("flow.")}
    for i, ck in enumerate(members):
        for k, v in ck["state_dict"].items():
            if k.startswith("flow."):
                sd[f"{_MEMBER}{i}.{k[len('flow.'):]}"] = v
    sd = storage_state_dict(sd)
    out = {**first, "state_dict": sd, "config": {**first["config"], "flow_members": len(members)}}
    out["ensemble"] = [{"flow_digest": prefix_digest(ck["state_dict"], "flow."), "train_seconds": ck.get("train_seconds")}
                       for ck in members]
    return out


def members_main(argv, description: str, combine: Callable[[list[dict]], dict], what: str) -> int:
    """The ``--members A.pt B.pt ... --out C.pt`` command of a checkpoint combiner (``combine``): a missing
    member or a :class:`CalibrationFileError` exits 2 with one line."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--members", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    for p in args.members:
        if not p.is_file():
            ap.error(f"no checkpoint at {p}")
    try:
        out = combine([torch.load(p, map_location="cpu", weights_only=True) for p in args.members])
    except CalibrationFileError as exc:
        ap.error(str(exc))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    print(f"{len(args.members)} {what} -> {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")
    return 0


def main(argv=None) -> int:
    return members_main(argv, __doc__.splitlines()[0], assemble, "flows")


if __name__ == "__main__":
    raise SystemExit(main())
