"""Retrieval keys: more phrasings to read a prompt by, each read as a training prompt of its own action."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from examples.safeflow.data import PromptBank, load_clips, prompt_bank, read_paraphrases
from examples.safeflow.fidelity import HERE, read_prompt_set
from examples.safeflow.fidelity_eval import SETS
from examples.safeflow.flow import VelocityField
from examples.safeflow.generator import SafeFlowModel
from examples.safeflow.text_keys import KEYS, PARAPHRASES, keep_unchanged_keys, key_table, with_keys
from flowguard.errors import InputValidationError


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _bank():
    rng = np.random.default_rng(0)
    emb = _unit(rng.normal(size=(4, 384))).astype(np.float32)
    return PromptBank(["walk", "stroll", "crawl", "stand"], [3], [[0, 1], [2]],
                      [{"walk"}, {"walk"}, {"crawl"}, {"stand"}]), emb


def test_a_key_reads_as_the_nearest_bank_prompt_of_its_own_action_not_the_nearest_overall():
    bank, emb = _bank()
    # a crawl phrasing worded like "walk" (nearest overall: row 0) and a walk phrasing nearer "stroll"
    crawl_like_walk = _unit(emb[0] + 0.3 * emb[2])
    walk_like_stroll = _unit(emb[1] + 0.2 * emb[0])
    keys, values = key_table(bank, emb, {"crawl": ["crawl ahead"], "walk": ["amble"]},
                             np.stack([crawl_like_walk, walk_like_stroll]))
    assert keys.shape == (6, 384)
    np.testing.assert_array_equal(values, [0, 1, 2, 3, 2, 1])  # bank rows are their own keys
    np.testing.assert_allclose(keys[:4], emb)


def test_a_key_of_an_action_no_training_prompt_labels_is_refused():
    bank, emb = _bank()
    with pytest.raises(InputValidationError, match="no training prompt"):
        key_table(bank, emb, {"backflip": ["do a backflip"]}, emb[:1])
    with pytest.raises(InputValidationError, match="embeddings"):
        key_table(bank, emb, {"walk": ["a", "b"]}, emb[:1])


def test_the_field_reads_a_prompt_through_its_keys_and_only_ever_sees_bank_rows():
    bank, emb = _bank()
    crawl_like_walk = _unit(emb[0] + 0.6 * emb[2])  # cosine 0.86 to "walk", 0.51 to "crawl"
    keys, values = key_table(bank, emb, {"crawl": ["crawl ahead"]}, crawl_like_walk[None])
    plain = VelocityField(adaln=True, text_bank=4, text_tau=0.05)
    keyed = VelocityField(adaln=True, text_bank=4, text_tau=0.05, text_keys=len(keys))
    for f in (plain, keyed):
        f.text_bank.copy_(torch.from_numpy(emb))
    keyed.key_bank.copy_(torch.from_numpy(keys))
    keyed.key_value.copy_(torch.from_numpy(values))
    q = torch.from_numpy(crawl_like_walk[None].astype(np.float32))
    # without the key the phrasing reads as "walk"; with it, as the crawl prompt
    assert float(plain.retrieve(q)[0] @ torch.from_numpy(emb[0])) > 0.99
    assert float(keyed.retrieve(q)[0] @ torch.from_numpy(emb[2])) > 0.9
    # a training prompt still reads as itself; the one the key was worded like, mostly
    r = keyed.retrieve(torch.from_numpy(emb)).numpy()
    np.testing.assert_allclose(r[1:], emb[1:], atol=1e-3)
    assert r[0] @ emb[0] > 0.9


def test_keys_attach_to_a_checkpoint_that_then_loads_strictly():
    model = SafeFlowModel(adaln=True, text_bank=4)
    bank, emb = _bank()
    for net in (model.flow, model.reflow):
        net.text_bank.copy_(torch.from_numpy(emb))
    keys, values = key_table(bank, emb, {"crawl": ["crawl ahead"]}, emb[:1])
    ck = with_keys({"config": model.config, "state_dict": model.state_dict()}, keys, values)
    again = with_keys(ck, keys, values)  # re-attaching replaces, not stacks
    loaded = SafeFlowModel(**again["config"])
    loaded.load_state_dict(again["state_dict"])  # strict
    assert again["config"]["text_keys"] == 5
    np.testing.assert_array_equal(loaded.reflow.key_value.numpy(), values)
    with pytest.raises(InputValidationError, match="no prompt bank"):
        with_keys({"config": SafeFlowModel().config, "state_dict": {}}, keys, values)


def test_a_resumed_save_keeps_its_fields_keys_bit_for_bit_when_only_re_encoded():
    bank, emb = _bank()
    keys, values = key_table(bank, emb, {"crawl": ["crawl ahead"]}, emb[:1])
    net = VelocityField(adaln=True, text_bank=4, text_keys=len(keys))
    net.key_bank.copy_(torch.from_numpy(keys))
    net.key_value.copy_(torch.from_numpy(values))
    noisy = keys + np.float32(2.5e-7) * np.sign(np.random.default_rng(0).normal(size=keys.shape)).astype(np.float32)
    assert not np.array_equal(noisy, keys)
    kept_k, kept_v = keep_unchanged_keys(net, noisy, values)  # the same phrasings, re-embedded
    assert kept_k.tobytes() == keys.tobytes() and np.array_equal(kept_v, values)
    moved = keys.copy()
    moved[-1] = emb[2]  # another phrasing: the new table
    assert keep_unchanged_keys(net, moved, values)[0] is moved
    other = values.copy()
    other[-1] = (values[-1] + 1) % 4
    assert keep_unchanged_keys(net, noisy, other)[1] is other
    longer = np.concatenate([keys, keys[:1]])
    assert keep_unchanged_keys(net, longer, np.r_[values, 0])[0] is longer
    assert keep_unchanged_keys(VelocityField(adaln=True, text_bank=4), noisy, values)[0] is noisy  # no keys yet


def test_the_key_phrasings_are_out_of_the_prompt_sets():
    """The held-out and dev phrasings (every prompt set) must stay unseen: no key within cosine 0.9 of one (MiniLM)."""
    from flowguard.encoders import get_encoder

    keys = [p for ps in read_paraphrases(KEYS).values() for p in ps]
    assert len(keys) >= 80
    held = [p for path in SETS.values() for _, p in read_prompt_set(path)]
    enc = get_encoder("minilm")
    cos = _unit(np.asarray(enc.encode(keys))) @ _unit(np.asarray(enc.encode(held))).T
    assert cos.max() < 0.9, (keys[int(cos.max(1).argmax())], float(cos.max()))


def test_the_rebuilt_prompt_bank_is_the_shipped_checkpoints_and_every_key_action_is_in_it(motions):
    ck = torch.load(HERE / "checkpoint" / "safeflow.pt", map_location="cpu", weights_only=True)
    bank = prompt_bank(load_clips(motions), read_paraphrases(PARAPHRASES))
    assert bank.prompts == list(ck["prompts"])
    assert {"stand"} == set().union(*(bank.actions[i] for i in bank.stand_ids))
    labelled = set().union(*bank.actions)
    assert set(read_paraphrases(KEYS)) <= labelled


def test_read_as_sums_the_retrieval_weight_per_evaluation_action():
    from examples.safeflow.text_keys import read_as

    bank, emb = _bank()
    f = VelocityField(adaln=True, text_bank=4, text_tau=0.05)
    f.text_bank.copy_(torch.from_numpy(emb))
    accepted = {"walk": ("walk",), "crawl": ("crawl",), "stand": ("stand",)}
    q = torch.from_numpy(np.stack([emb[2], _unit(emb[0] + emb[1])]).astype(np.float32))
    crawl, between_walks = read_as(f, bank, q, accepted)
    assert crawl["crawl"] > 0.99
    # halfway between the two walk prompts: both walk rows' weight lands on "walk"
    assert between_walks["walk"] > 0.99 and sum(between_walks.values()) == pytest.approx(1.0)
    # a row that labels two actions splits its weight between them
    shared = PromptBank(bank.prompts, bank.stand_ids, bank.clip_ids, [{"walk"}, {"walk", "crawl"}, {"crawl"}, {"stand"}])
    (m,) = read_as(f, shared, torch.from_numpy(emb[1:2]), accepted)
    assert m["walk"] == pytest.approx(0.5, abs=1e-3) and m["crawl"] == pytest.approx(0.5, abs=1e-3)
