"""More phrasings to read a prompt by: retrieval keys for the velocity fields' prompt bank.

The fields read a prompt as a softmax(cosine / tau) mix of their training prompts' embeddings
(``VelocityField.retrieve``). With few training phrasings per action, MiniLM's cosine follows
shared words more than meaning: "crawl ahead slowly" lands on the training prompt "walk ahead
slowly". Keys add phrasings to match against (``text_keys.tsv``: action, phrasing) without
adding anything the field has to learn: each key reads as the bank row *of its own action*
nearest to it, so the field's input is still a mix of training prompts, and a checkpoint
gains keys without retraining.

    python -m examples.safeflow.text_keys --checkpoint CK/safeflow.pt --out CK2/safeflow.pt
    python -m examples.safeflow.text_keys --report [--checkpoint CK]   # how the dev / held-out phrasings read
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from flowguard.errors import CalibrationFileError, InputValidationError

from .data import PromptBank, default_motions_dir, load_clips, prompt_bank, read_paraphrases, with_mirrored
from .ensemble import field_prefixes

HERE = Path(__file__).resolve().parent
KEYS = HERE / "text_keys.tsv"
PARAPHRASES = HERE / "paraphrases.tsv"


def key_table(bank: PromptBank, bank_emb: np.ndarray, phrasings: dict, key_emb: np.ndarray):
    """(keys (N + K, D), values (N + K,) int64): the N bank rows are their own keys; key phrasing
    k of action a (``phrasings``: action -> [phrasings], in order, embedded as ``key_emb``)
    reads as the bank row labelling a whose embedding is nearest to it (cosine)."""
    rows = [(a, p) for a, ps in phrasings.items() for p in ps]
    if len(rows) != len(key_emb):
        raise InputValidationError(f"{len(rows)} key phrasings but {len(key_emb)} embeddings")
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True).clip(1e-6)  # noqa: E731
    bn, kn = unit(np.asarray(bank_emb, np.float64)), unit(np.asarray(key_emb, np.float64))
    values = []
    for (action, phrase), e in zip(rows, kn):
        own = [i for i, acts in enumerate(bank.actions) if action in acts]
        if not own:
            raise InputValidationError(f"key {phrase!r}: no training prompt labels the action {action!r}")
        values.append(own[int(np.argmax(bn[own] @ e))])
    keys = np.concatenate([np.asarray(bank_emb, np.float32), np.asarray(key_emb, np.float32)])
    return keys, np.r_[np.arange(len(bank_emb)), values].astype(np.int64)


def keep_unchanged_keys(net, keys: np.ndarray, values: np.ndarray, atol: float = 1e-5):
    """(keys, values): ``net``'s own key tables where ``keys`` / ``values`` are the same table re-encoded
    (equal values, keys within ``atol``: MiniLM's float noise, ~1e-7), else the new ones.

    A ``train.py --resume`` run re-embeds the key phrasings when it saves; keeping the resumed field's
    tensors bit for bit keeps its teacher's digest, so the next run resumed from it still reads the
    ``--teacher-cache`` its teacher pairs were written to (instead of relabelling them, ~6 min here)."""
    old_keys, old_values = getattr(net, "key_bank", None), getattr(net, "key_value", None)
    if old_keys is None or old_values is None or tuple(old_keys.shape) != keys.shape:
        return keys, values
    old_k, old_v = old_keys.detach().cpu().numpy(), old_values.detach().cpu().numpy()
    if not np.array_equal(old_v, values) or not np.allclose(old_k, keys, rtol=0, atol=atol):
        return keys, values
    return old_k, old_v


def with_keys(ck: dict, keys: np.ndarray, values: np.ndarray) -> dict:
    """A checkpoint dict whose two velocity fields read prompts through ``keys`` / ``values``."""
    if not ck["config"].get("text_bank"):
        raise InputValidationError("the checkpoint has no prompt bank (trained with --text-tau 0)")
    sd = {k: v for k, v in ck["state_dict"].items() if not k.endswith(("key_bank", "key_value"))}
    for net in ["reflow", *field_prefixes(ck["config"])]:
        sd[f"{net}.key_bank"] = torch.from_numpy(np.ascontiguousarray(keys, np.float32))
        sd[f"{net}.key_value"] = torch.from_numpy(np.ascontiguousarray(values, np.int64))
    return {**ck, "state_dict": sd, "config": {**ck["config"], "text_keys": int(len(keys))}}


def checkpoint_bank(ck: dict, motions: Optional[Path] = None, paraphrases: Path = PARAPHRASES) -> PromptBank:
    """The checkpoint's prompt bank rebuilt from the clips' labels and the paraphrases; its
    prompts must be the checkpoint's, row for row."""
    clips = load_clips(motions or default_motions_dir())
    if ck.get("recipe", {}).get("mirror", False):
        clips = with_mirrored(clips)
    bank = prompt_bank(clips, read_paraphrases(paraphrases))
    if "prompts" in ck and list(ck["prompts"]) != bank.prompts:
        raise CalibrationFileError("the checkpoint's prompts are not the bank rebuilt from the labels and "
                                   "paraphrases (other data or another paraphrase file?)")
    return bank


def read_as(net, bank: PromptBank, embeddings: torch.Tensor, accepted: dict) -> list[dict]:
    """Per prompt embedding (P, 384), the retrieval weight ``net`` (a VelocityField with a bank)
    puts on each evaluation action, summed over the bank rows that label it (``accepted``:
    evaluation action -> the data actions it stands for; a row labelling several actions splits
    its weight; data actions outside ``accepted`` keep their own name)."""
    with torch.no_grad():
        w = net.retrieval_weights(embeddings)
    rows = net.key_rows()
    name = {d: a for a, ds in accepted.items() for d in ds}
    out = []
    for wi in w:
        mass: dict = {}
        for k, row in enumerate(rows.tolist()):
            acts = bank.actions[row]
            for d in acts:
                a = name.get(d, d)
                mass[a] = mass.get(a, 0.0) + float(wi[k]) / len(acts)
        out.append(mass)
    return out


def report(ck: dict, bank: PromptBank, sets: dict) -> str:
    """Markdown: per prompt set, how many phrasings read mostly as their own action, and the others."""
    from .fidelity import ACCEPTED
    from .generator import SafeFlowModel
    from .train import _embed

    model = SafeFlowModel(**ck["config"])
    model.load_state_dict(ck["state_dict"])
    lines = []
    for set_name, rows in sets.items():
        reads = read_as(model.reflow, bank, torch.from_numpy(_embed([p for _, p in rows])), ACCEPTED)
        right = [max(m, key=m.get) == a for (a, _), m in zip(rows, reads)]
        lines.append(f"{set_name}: {sum(right)} of {len(rows)} phrasings read mostly as their own action")
        for (a, prompt), m, ok in zip(rows, reads, right):
            if not ok or m.get(a, 0.0) < 0.6:
                top = ", ".join(f"{k} {100 * v:.0f} %" for k, v in sorted(m.items(), key=lambda kv: -kv[1])[:3])
                lines.append(f"  {a}: {prompt!r} -> {top}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=HERE / "checkpoint" / "safeflow.pt")
    ap.add_argument("--out", type=Path, default=None, help="write the checkpoint with the keys here")
    ap.add_argument("--report", action="store_true",
                    help="print how the checkpoint reads the dev and held-out phrasings (action weights)")
    ap.add_argument("--keys", type=Path, default=KEYS)
    ap.add_argument("--motions", type=Path, default=None)
    args = ap.parse_args(argv)
    from .fidelity import read_prompt_set
    from .train import _embed

    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    bank = checkpoint_bank(ck, args.motions)
    if args.report:
        print(report(ck, bank, {n: read_prompt_set(HERE / f"{n}_prompts.tsv") for n in ("dev", "heldout")}))
        return 0
    if args.out is None:
        ap.error("--out is required unless --report")
    phrasings = read_paraphrases(args.keys)
    key_emb = _embed([p for ps in phrasings.values() for p in ps])
    bank_emb = ck["state_dict"]["reflow.text_bank"].numpy()  # the student and every teacher field share it
    keys, values = key_table(bank, bank_emb, phrasings, key_emb)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(with_keys(ck, keys, values), args.out)
    print(f"{len(keys) - len(bank_emb)} keys added to {len(bank_emb)} bank prompts -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
