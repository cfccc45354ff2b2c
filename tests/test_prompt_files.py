"""Prompt files: plain text and TSV/CSV tables with prompt and action columns."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from flowguard.errors import PromptError, PromptFileError
from flowguard.prompt_files import PromptSet, read_prompt_file, read_prompts

MOTIONS = Path(os.environ.get("FLOWGUARD_MOTIONS", Path(__file__).resolve().parents[2] / "shared" / "motions"))


def _write(tmp_path, name, text, encoding="utf-8"):
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


def test_plain_text_skips_blanks_and_comments(tmp_path):
    ps = read_prompts(_write(tmp_path, "p.txt", "# header comment\nwalk forward\n\n  squat down  \n"))
    assert ps.prompts == ("walk forward", "squat down") and ps.actions is None and not ps.has_actions


@pytest.mark.parametrize("name, text", [
    ("a.tsv", "clip\taction\tprompt\nc1\twalk\twalk forward\nc2\tsquat\tsquat down\n"),
    ("b.tsv", "Prompt\tAction\nwalk forward\twalk\nsquat down\tsquat\n"),
    ("c.tsv", "\ufeff ACTION \t prompt \nwalk\twalk forward\nsquat\tsquat down\n"),
    ("d.csv", "prompt,action,clip\nwalk forward,walk,c1\n\"squat down\",squat,c2\n"),
    ("e.txt", "# labels\naction\tprompt\nwalk\twalk forward\nsquat\tsquat down\n"),  # sniffed by header
])
def test_table_header_variants(tmp_path, name, text):
    ps = read_prompts(_write(tmp_path, name, text))
    assert ps.prompts == ("walk forward", "squat down")
    assert ps.actions == ("walk", "squat")


def test_csv_quoting_keeps_delimiters_and_quotes_inside_a_field(tmp_path):
    text = 'action,prompt\ncr7,"jump, turn and land with arms spread"\nbolt,"strike the ""bolt"" pose"\n'
    ps = read_prompts(_write(tmp_path, "q.csv", text))
    assert ps.prompts == ("jump, turn and land with arms spread", 'strike the "bolt" pose')
    tsv = 'action\tprompt\nwalk\t"walk\tslowly"\n'
    assert read_prompts(_write(tmp_path, "q.tsv", tsv)).prompts == ("walk\tslowly",)


def test_empty_action_is_none_and_a_prompt_column_alone_has_no_actions(tmp_path):
    ps = read_prompts(_write(tmp_path, "e.tsv", "action\tprompt\n\twalk forward\nsquat\tsquat down\n"))
    assert ps.actions == (None, "squat") and ps.has_actions
    only = read_prompts(_write(tmp_path, "o.csv", "prompt\nwalk forward\n"))
    assert only.actions is None and only.prompts == ("walk forward",)


@pytest.mark.parametrize("name, text, error, match", [
    ("n.tsv", "action\ttext\nwalk\twalk forward\n", PromptFileError, "no 'prompt' column"),
    ("r.tsv", "action\tprompt\nwalk\twalk forward\textra\n", PromptFileError, "row 2 has 3 fields"),
    ("e.tsv", "action\tprompt\nwalk\t  \n", PromptError, "row 2 has an empty prompt"),
    ("h.tsv", "action\tprompt\n", PromptError, "no prompts"),
    ("d.tsv", "prompt\tprompt\nx\ty\n", PromptFileError, "twice"),
    ("z.txt", "\n# nothing\n", PromptError, "no prompts"),
])
def test_malformed_files_raise_typed_errors(tmp_path, name, text, error, match):
    with pytest.raises(error, match=match):
        read_prompts(_write(tmp_path, name, text))


def test_missing_binary_and_non_utf8_files_are_prompt_file_errors(tmp_path):
    with pytest.raises(PromptFileError, match="not found"):
        read_prompts(tmp_path / "absent.txt")
    (tmp_path / "latin1.txt").write_bytes("caf\xe9 dance\n".encode("latin-1"))
    with pytest.raises(PromptFileError, match="not UTF-8"):
        read_prompts(tmp_path / "latin1.txt")
    (tmp_path / "bin.txt").write_bytes(b"walk\x00\x01\x02\n")
    with pytest.raises(PromptFileError, match="NUL"):
        read_prompts(tmp_path / "bin.txt")


def test_unique_drops_repeats_and_refuses_conflicting_actions():
    ps = PromptSet(("Walk forward", "walk  forward", "squat"), ("walk", "walk", "squat")).unique()
    assert ps.prompts == ("Walk forward", "squat") and ps.actions == ("walk", "squat")
    with pytest.raises(PromptError, match="labelled both"):
        PromptSet(("walk", "walk"), ("walk", "run")).unique()


def test_concat_gives_plain_files_no_action():
    joined = PromptSet.concat([PromptSet(("a", "b"), ("x", "y")), PromptSet(("c",))])
    assert joined.prompts == ("a", "b", "c") and joined.actions == ("x", "y", None)
    assert PromptSet.concat([PromptSet(("a",)), PromptSet(("b",))]).actions is None


@pytest.mark.skipif(not (MOTIONS / "labels.tsv").is_file(), reason="labels.tsv not found (set FLOWGUARD_MOTIONS)")
def test_labels_tsv_reads_prompts_and_actions_not_clip_names():
    ps = read_prompts(MOTIONS / "labels.tsv")
    assert all("\t" not in p for p in ps.prompts) and not any(p.startswith("asap_") for p in ps.prompts)
    u = ps.unique()
    assert len(u) == 84 and len(set(u.actions)) == 25
    assert read_prompt_file(MOTIONS / "labels.tsv") == list(ps.prompts)
