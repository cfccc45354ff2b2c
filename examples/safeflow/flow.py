"""Transformer velocity field v(z, u | history, text) and its classifier-free-guided use."""

from __future__ import annotations

import math

import torch
from torch import nn

from .data import CLOCK_CAP, T_HIST
from .features import FEAT_DIM


class AdaLNBlock(nn.Module):
    """Pre-norm transformer block whose norms are scaled, shifted and gated by a condition
    vector (DiT's adaLN-Zero): the text acts on every layer, not only through one token."""

    def __init__(self, d_model: int, heads: int, ff: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False)
        self.ff = nn.Sequential(nn.Linear(d_model, ff), nn.GELU(), nn.Linear(ff, d_model))
        self.mod = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))
        nn.init.zeros_(self.mod[1].weight)
        nn.init.zeros_(self.mod[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2 = self.mod(c)[:, None].chunk(6, -1)
        h = self.norm1(x) * (1 + s1) + b1
        x = x + g1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x) * (1 + s2) + b2
        return x + g2 * self.ff(h)


class VelocityField(nn.Module):
    """Small pre-norm transformer over latent tokens plus time, text and history tokens.

    The latent z (B, latent_dim) is cut into ``n_tokens`` tokens; text (B, 384) and the two
    history frames (B, 2, 56) are tokens too, so attention mixes condition and latent.
    ``text=None`` rows use a learned null token (classifier-free guidance).

    With ``adaln`` the blocks are :class:`AdaLNBlock` conditioned on time + text, and the text
    embedding is centred on the training prompts' mean (``text_mean``) and renormalised first:
    MiniLM embeddings of short motion labels share a large common component, which left the
    prompts close together. ``hist_mask`` (training only) replaces the history tokens by a
    learned null history (history dropout).

    With ``clock`` (adaln only) the condition row ``text`` is (B, 384 + 1): the prompt embedding, then
    the prompt clock (frames since the prompted action began, read up to ``data.CLOCK_CAP``), which
    joins time and text in every block's condition; it is not dropped with the text (CFG), and its
    embedding starts at zero, so a clocked field starts as the field without it.
    """

    def __init__(self, latent_dim: int = 64, n_tokens: int = 4, d_model: int = 128,
                 layers: int = 3, heads: int = 4, text_dim: int = 384, adaln: bool = False,
                 text_bank: int = 0, text_tau: float = 0.05, text_keys: int = 0, clock: bool = False):
        super().__init__()
        if clock and not adaln:
            raise ValueError("the prompt clock conditions the AdaLN blocks: it needs adaln=True")
        self.latent_dim, self.n_tokens, self.adaln, self.text_dim = latent_dim, n_tokens, adaln, text_dim
        self.text_tau = text_tau
        if text_bank:
            # the training prompts' embeddings (filled by train.py): a prompt is read as a
            # softmax(cosine / tau)-weighted mix of them, so an unseen phrasing lands on the
            # training prompts it is closest to rather than somewhere the field never saw
            self.register_buffer("text_bank", torch.zeros(text_bank, text_dim))
        else:
            self.text_bank = None
        if text_bank and text_keys:
            # more phrasings to match a prompt against (text_keys.py): key k reads as the bank
            # row key_value[k], so the field still only ever sees mixes of its training prompts
            self.register_buffer("key_bank", torch.zeros(text_keys, text_dim))
            self.register_buffer("key_value", torch.zeros(text_keys, dtype=torch.long))
        else:
            self.key_bank = self.key_value = None
        self.tok = latent_dim // n_tokens
        self.z_in = nn.Linear(self.tok, d_model)
        self.text_in = nn.Linear(text_dim, d_model)
        self.hist_in = nn.Linear(FEAT_DIM, d_model)
        self.null_text = nn.Parameter(torch.zeros(d_model))
        self.time_mlp = nn.Sequential(nn.Linear(64, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        if clock:
            self.clock_mlp = nn.Sequential(nn.Linear(32, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
            nn.init.zeros_(self.clock_mlp[2].weight)
            nn.init.zeros_(self.clock_mlp[2].bias)
        else:
            self.clock_mlp = None
        self.pos = nn.Parameter(torch.randn(n_tokens + 2 + T_HIST, d_model) * 0.02)
        if adaln:
            self.register_buffer("text_mean", torch.zeros(text_dim))
            self.null_hist = nn.Parameter(torch.zeros(T_HIST, d_model))
            self.blocks = nn.ModuleList(AdaLNBlock(d_model, heads, 2 * d_model) for _ in range(layers))
        else:
            layer = nn.TransformerEncoderLayer(d_model, heads, 2 * d_model, dropout=0.0,
                                               batch_first=True, norm_first=True, activation="gelu")
            self.body = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, self.tok)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def load_from_shallower(self, state: dict) -> None:
        """Load the state of a field with fewer AdaLN blocks (the student initialised from its
        teacher): the shared entries are copied, and the extra blocks keep their adaLN-Zero
        initialisation, whose zero gates make each of them the identity, so the deeper field
        starts as exactly the shallower one."""
        if not self.adaln:
            raise ValueError("only AdaLN fields can be deepened (their extra blocks start as the identity)")
        try:
            missing, unexpected = self.load_state_dict(state, strict=False)
        except RuntimeError as exc:  # a tensor of another size
            raise ValueError(f"not a shallower field of the same shape: {str(exc).splitlines()[-1].strip()}") from exc
        if unexpected or any(not k.startswith("blocks.") for k in missing):
            raise ValueError(f"not a shallower field of the same shape: missing {missing[:3]}, unexpected {unexpected[:3]}")

    def _time(self, u: torch.Tensor) -> torch.Tensor:
        half = 32
        freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=u.dtype) / half)
        a = 100.0 * u[:, None] * freqs[None]
        return self.time_mlp(torch.cat([a.sin(), a.cos()], -1))

    def _clock(self, frames: torch.Tensor) -> torch.Tensor:
        """(B,) frames since the action began -> (B, d_model): sines of the clock read up to the cap."""
        frac = frames.clamp(0, CLOCK_CAP) / CLOCK_CAP
        freqs = torch.exp(torch.linspace(0.0, math.log(32.0), 16, dtype=frames.dtype))
        a = math.pi * frac[:, None] * freqs[None]
        return self.clock_mlp(torch.cat([a.sin(), a.cos()], -1))

    def split_condition(self, text: torch.Tensor) -> tuple:
        """The condition row -> (prompt embedding (B, 384), clock (B,) or None), checking its width."""
        want = self.text_dim + (1 if self.clock_mlp is not None else 0)
        if text.shape[-1] != want:
            raise ValueError(f"this field reads a condition row of {want} columns "
                             f"({'embedding + prompt clock' if self.clock_mlp is not None else 'the embedding'}); "
                             f"got {text.shape[-1]}")
        if self.clock_mlp is None:
            return text, None
        return text[:, :-1], text[:, -1]

    def key_rows(self) -> torch.Tensor:
        """(K,) the bank row each retrieval key reads as (the bank's own rows without keys)."""
        return torch.arange(len(self.text_bank)) if self.key_value is None else self.key_value

    def retrieval_weights(self, text: torch.Tensor) -> torch.Tensor:
        """(B, 384) prompt embeddings -> (B, K) softmax(cosine / tau) over the keys (the bank
        itself, or ``key_bank``); key k reads as bank row ``key_rows()[k]``."""
        keys = self.text_bank if self.key_bank is None else self.key_bank
        keys = keys / keys.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        sim = (text / text.norm(dim=-1, keepdim=True).clamp_min(1e-6)) @ keys.T
        return torch.softmax(sim / self.text_tau, -1)

    def retrieve(self, text: torch.Tensor) -> torch.Tensor:
        """(B, 384) prompt embeddings -> their soft nearest mix of ``text_bank`` rows, (B, 384)."""
        values = self.text_bank if self.key_value is None else self.text_bank[self.key_value]
        return self.retrieval_weights(text) @ values

    def forward(self, z, u, hist, text, text_mask=None, hist_mask=None):
        """z (B, D), u (B,), hist (B, 2, 56), text (B, 384), or (B, 385) with the prompt clock last
        (``clock``); text_mask (B,) bool, False = null text; hist_mask (B,) bool, False = null history
        (adaln only)."""
        B = z.shape[0]
        text, clock = self.split_condition(text)
        zt = self.z_in(z.view(B, self.n_tokens, self.tok))
        if self.text_bank is not None:
            text = self.retrieve(text)
        if self.adaln:
            text = text - self.text_mean
            text = text / text.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        tt = self.text_in(text)
        if text_mask is not None:
            tt = torch.where(text_mask[:, None], tt, self.null_text.expand_as(tt))
        ht = self.hist_in(hist)
        if hist_mask is not None and self.adaln:
            ht = torch.where(hist_mask[:, None, None], ht, self.null_hist.expand_as(ht))
        tu = self._time(u)
        x = torch.cat([zt, tu[:, None], tt[:, None], ht], 1) + self.pos
        if self.adaln:
            c = tu + tt
            if clock is not None:
                c = c + self._clock(clock)
            for blk in self.blocks:
                x = blk(x, c)
        else:
            x = self.body(x)
        return self.out(self.norm(x[:, :self.n_tokens])).reshape(B, -1)


class FlowEnsemble(nn.Module):
    """The mean velocity of independently trained fields on one VAE latent (a deep ensemble).

    Measured (examples/safeflow/README.md, tenth round): four flows that differ only in their
    training seed each show a different subset of the actions (dev fidelity 42-57 %, rules v3); the
    mean of their velocities shows more than any of them (60.5 %). Each member reads the prompt
    through its own copy of the prompt bank, its keys and the text centring, identical in all of
    them (checked when the ensemble is assembled, ``ensemble.py``).
    """

    def __init__(self, members: list[VelocityField]):
        super().__init__()
        if len(members) < 2:
            raise ValueError("an ensemble needs at least two fields")
        self.members = nn.ModuleList(members)

    def forward(self, z, u, hist, text, text_mask=None, hist_mask=None):
        v = self.members[0](z, u, hist, text, text_mask, hist_mask)
        for m in self.members[1:]:
            v = v + m(z, u, hist, text, text_mask, hist_mask)
        return v / len(self.members)


def condition_row(embedding: torch.Tensor, clock: torch.Tensor | None) -> torch.Tensor:
    """(B, 384) prompt embeddings -> a field's condition row: as is, or with the prompt clock (B,)
    (frames since the action began) appended as column 385 (a clocked field)."""
    if clock is None:
        return embedding
    return torch.cat([embedding, clock.to(embedding.dtype)[:, None]], 1)


def with_clock_lag(rows: torch.Tensor, max_lag: int, generator: torch.Generator) -> torch.Tensor:
    """Condition rows of a clocked field (B, 384 + 1) with each clock read late: plus a whole number of
    frames drawn uniformly from [0, ``max_lag``] (from ``generator``, so no other stream moves). A field
    trained on them meets a history that lags its clock (a slow onset it has not started yet) as data
    rather than as a state no window has: the action can still begin a little later. ``max_lag`` 0: the
    rows as they are."""
    if max_lag <= 0:
        return rows
    out = rows.clone()
    out[:, -1] += torch.randint(0, int(max_lag) + 1, (len(rows),), generator=generator).to(rows.dtype)
    return out


def cfg_scale(u, start: torch.Tensor, end: torch.Tensor):
    """CFG scale decaying linearly from ``start`` (u = 0) to ``end`` (u = 1)."""
    return start + (end - start) * u


def guided_cfg_velocity(model: VelocityField | FlowEnsemble, z, u, hist, text, cfg_start, cfg_end):
    """v_uncond + s(u) (v_cond - v_uncond); rows with s = 1 everywhere skip the unconditional pass."""
    B = z.shape[0]
    if not isinstance(u, torch.Tensor) or u.ndim == 0:
        u = torch.full((B,), float(u), dtype=z.dtype)
    if bool(((cfg_start == 1) & (cfg_end == 1)).all()):
        return model(z, u, hist, text)
    mask = torch.cat([torch.ones(B, dtype=torch.bool), torch.zeros(B, dtype=torch.bool)])
    v = model(torch.cat([z, z]), torch.cat([u, u]), torch.cat([hist, hist]), torch.cat([text, text]), mask)
    vc, vu = v[:B], v[B:]
    s = cfg_scale(u, cfg_start, cfg_end)[:, None]
    return vu + s * (vc - vu)
