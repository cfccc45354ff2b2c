"""Average the NFE-1 student over several distillation runs of one teacher (a weight soup).

    python -m examples.safeflow.student_soup --members A/safeflow.pt B/safeflow.pt ... --out DIR/safeflow.pt

Each member is a ``safeflow.pt`` whose student was distilled from the same VAE and flow, every
run started from one student (``train.py --resume R --student-init resumed``, continued from one
another or with another ``--student-seed``). Such runs land a few points apart on the dev
fidelity (+-3-5 points a run) around one basin; the mean of their weights (Wortsman et al. 2022,
"Model soups") stays in it: measured over nine soups, about 2 points above the members' mean
fidelity and lower violation rates than theirs (examples/safeflow/README.md, fifteenth round),
at one student's size and latency.

The result is the first member with ``reflow``'s parameters replaced by the members' mean
(float32). What must be one teacher is checked: model config, prompt bank, and every tensor
outside the student bit for bit (VAE, statistics, standing pose, the flow's weights), except the
text buffers (prompt bank, retrieval keys, their mean), which ``train.py`` saves re-encoded until
``text_keys.keep_unchanged_keys`` (differences ~1e-7): those must agree within 1e-5 and are the first member's. The student's own
text buffers are the first member's likewise.
"""

from __future__ import annotations

import torch

from flowguard.errors import CalibrationFileError

from .ensemble import check_same_model, members_main, prefix_digest

__all__ = ["average_students", "TEXT_BUFFERS"]

# re-encoded from the prompt phrasings by older saves: equal up to the text encoder's float noise
TEXT_BUFFERS = ("text_mean", "text_bank", "key_bank", "key_value")
_STUDENT = "reflow."
_TEXT_TOLERANCE = 1e-5


def _check_one_teacher(i: int, ck: dict, first: dict) -> None:
    check_same_model(i, ck, first)
    sd, ref = ck["state_dict"], first["state_dict"]
    if set(sd) != set(ref):
        raise CalibrationFileError(f"member {i} has other tensors: {sorted(set(sd) ^ set(ref))[:4]}")
    for k, v in ref.items():
        if k.endswith(TEXT_BUFFERS):
            if sd[k].shape != v.shape or not torch.allclose(sd[k].float(), v.float(), rtol=0, atol=_TEXT_TOLERANCE):
                raise CalibrationFileError(f"member {i} reads the prompts otherwise ({k})")
        elif not k.startswith(_STUDENT) and not torch.equal(sd[k], v):
            raise CalibrationFileError(f"member {i} differs from member 0 in {k}: not distilled from the same teacher")
        elif k.startswith(_STUDENT) and sd[k].shape != v.shape:
            raise CalibrationFileError(f"member {i}'s student has another shape at {k}")


def average_students(members: list[dict]) -> dict:
    """A checkpoint dict: the first member with its student's parameters replaced by the members' mean.

    Raises:
        CalibrationFileError: fewer than two members, or members that are not students of one
            teacher (another config, prompt bank, VAE, statistics or flow, or another student shape).
    """
    if len(members) < 2:
        raise CalibrationFileError("a soup needs at least two member checkpoints")
    first = members[0]
    for i, ck in enumerate(members[1:], start=1):
        _check_one_teacher(i, ck, first)
    sd = dict(first["state_dict"])
    for k, v in sd.items():
        if k.startswith(_STUDENT) and v.is_floating_point() and not k.endswith(TEXT_BUFFERS):
            sd[k] = torch.stack([ck["state_dict"][k].float() for ck in members]).mean(0).to(v.dtype)
    return {**first, "state_dict": sd,
            "student_soup": [{"student_digest": prefix_digest(ck["state_dict"], _STUDENT), "train_seconds": ck.get("train_seconds")}
                             for ck in members]}


def main(argv=None) -> int:
    return members_main(argv, __doc__.splitlines()[0], average_students, "students")


if __name__ == "__main__":
    raise SystemExit(main())
