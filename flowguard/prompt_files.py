"""Prompt files for Stage 1: plain text, or TSV/CSV with a ``prompt`` column.

Two formats are read:

* plain text: one prompt a line; blank lines and lines starting with ``#`` are
  skipped;
* a table (TSV or CSV) whose header names a ``prompt`` column and optionally an
  ``action`` column (the label of the motion the prompt asks for, e.g.
  ``labels.tsv``). Other columns (``clip``, ...) are ignored. Header names are
  matched case-insensitively after stripping spaces (and a UTF-8 BOM). Fields
  follow the ``csv`` module's quoting rules, so ``"jump, turn and land"`` is
  one field. An empty action cell means "no action given".

A file is a table when its name ends in ``.tsv`` or ``.csv``, or when its first
non-comment line splits on tabs into fields one of which is ``prompt``.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from .errors import PromptError, PromptFileError

__all__ = ["PromptSet", "read_prompt_file", "read_prompts"]


@dataclass(frozen=True)
class PromptSet:
    """Prompts read from one or more files.

    Attributes:
        prompts: N prompt strings, as written (not normalised).
        actions: N action labels (``None`` where a row gave none), or ``None``
            when no file had an ``action`` column.
    """

    prompts: tuple[str, ...]
    actions: tuple[str | None, ...] | None = None

    def __len__(self) -> int:
        return len(self.prompts)

    @property
    def has_actions(self) -> bool:
        """True when at least one prompt carries an action."""
        return self.actions is not None and any(a is not None for a in self.actions)

    def without_actions(self) -> PromptSet:
        return PromptSet(self.prompts, None)

    def unique(self) -> PromptSet:
        """Drop repeated prompts (compared normalised), keeping the first.

        Tables such as ``labels.tsv`` repeat a prompt once per clip; a repeated
        prompt would sit in the training set next to its own copy and make
        every left-out score look like a perfect match.

        Raises:
            PromptError: one prompt is given two different actions.
        """
        from .encoders import normalize_prompt

        seen: dict[str, str | None] = {}
        keep = []
        for i, p in enumerate(self.prompts):
            key = normalize_prompt(p)
            act = self.actions[i] if self.actions is not None else None
            if key in seen:
                if act is not None and seen[key] is not None and act != seen[key]:
                    raise PromptError(f"prompt {p!r} is labelled both {seen[key]!r} and {act!r}; "
                                      "give each prompt one action")
                continue
            seen[key] = act
            keep.append(i)
        acts = None if self.actions is None else tuple(self.actions[i] for i in keep)
        return PromptSet(tuple(self.prompts[i] for i in keep), acts)

    @staticmethod
    def concat(sets: list[PromptSet]) -> PromptSet:
        """Join several sets; rows of a set without actions get ``None``."""
        prompts = tuple(p for s in sets for p in s.prompts)
        if not any(s.actions is not None for s in sets):
            return PromptSet(prompts, None)
        acts = tuple(a for s in sets for a in (s.actions or (None,) * len(s)))
        return PromptSet(prompts, acts)


def _is_comment_or_blank(line: str) -> bool:
    s = line.strip()
    return not s or s.startswith("#")


def _delimiter(path: Path, lines: list[str]) -> str | None:
    """``"\\t"`` or ``","`` for a table, None for plain text."""
    suffix = path.suffix.lower()
    if suffix == ".tsv":
        return "\t"
    if suffix == ".csv":
        return ","
    first = next((ln for ln in lines if not _is_comment_or_blank(ln)), "")
    if "\t" in first and "prompt" in (f.strip().lower() for f in first.split("\t")):
        return "\t"
    return None


def _read_table(path: Path, text: str, delimiter: str) -> PromptSet:
    body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    rows = [r for r in csv.reader(io.StringIO(body), delimiter=delimiter)
            if any(f.strip() for f in r)]
    if not rows:
        raise PromptError(f"{path}: empty table (expected a header with a 'prompt' column)")
    header = [h.strip().lower() for h in rows[0]]
    if "prompt" not in header:
        raise PromptFileError(f"{path}: header {rows[0]!r} has no 'prompt' column; "
                              "name the column of prompts 'prompt' (and optionally one 'action')")
    for name in ("prompt", "action"):
        if header.count(name) > 1:
            raise PromptFileError(f"{path}: header names {name!r} twice")
    ip = header.index("prompt")
    ia = header.index("action") if "action" in header else None
    prompts, actions = [], []
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise PromptFileError(f"{path}: row {lineno} has {len(row)} fields, the header has "
                                  f"{len(header)} (quote fields that hold the delimiter)")
        prompt = row[ip].strip()
        if not prompt:
            raise PromptError(f"{path}: row {lineno} has an empty prompt")
        prompts.append(prompt)
        if ia is not None:
            actions.append(row[ia].strip() or None)
    if not prompts:
        raise PromptError(f"{path}: the table has a header but no prompts")
    return PromptSet(tuple(prompts), tuple(actions) if ia is not None else None)


def read_prompts(path) -> PromptSet:
    """Read a prompt file (plain text or TSV/CSV table, see the module docstring).

    Args:
        path: the file.

    Returns:
        A :class:`PromptSet` in file order (repeats kept; see
        :meth:`PromptSet.unique`).

    Raises:
        PromptFileError: no such file, not UTF-8 text, or a malformed table.
        PromptError: the file holds no prompt, or a table row an empty one.
    """
    path = Path(path)
    if not path.is_file():
        raise PromptFileError(f"prompt file not found: {path}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PromptFileError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); "
                              "give a text file, one prompt a line") from None
    except OSError as exc:
        raise PromptFileError(f"{path}: cannot be read ({exc.strerror})") from None
    if "\x00" in text:
        raise PromptFileError(f"{path}: holds NUL bytes (a binary file?); give a text file")
    lines = text.splitlines()
    delimiter = _delimiter(path, lines)
    if delimiter is not None:
        return _read_table(path, text, delimiter)
    prompts = [ln.strip() for ln in lines if not _is_comment_or_blank(ln)]
    if not prompts:
        raise PromptError(f"{path}: no prompts (one per line expected)")
    return PromptSet(tuple(prompts), None)


def read_prompt_file(path) -> list[str]:
    """The prompts of a file as a list (any action column dropped)."""
    return list(read_prompts(path).prompts)
