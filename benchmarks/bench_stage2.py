"""Stage 2 benchmark: cost and accuracy of R for each method, batch 1, one CPU thread.

Two velocity fields are defined here (no dependency on examples/): an MLP over a 128-d latent
and a pre-norm transformer of the reference generator's size (128-d latent cut into 8 tokens
of 16, 4 layers, width 256, 4 heads, plain matmul/softmax attention, a text token of 384).

For each field it prints, as medians of interleaved repeats:
  * one plain forward (batch 1) and the floor of each method: one batched forward of its own
    evaluations (M+1 rows for forward-diff, M with v handed in, 2M central, M for jvp/vjp);
  * R with M = 16 for each method, its ratio to the plain forward and to its own floor;
  * the relative error of R against a float64 ``torch.autograd.functional.jacobian`` reference
    with the same probes, and the bound std(g - g_ref) / R that ``method="auto"`` thresholds,
    max over several random latents and probe draws;
  * what ``method="auto"`` picked, and whether the target holds: the fastest method with
    error <= 1e-3 costs <= 1.15x its floor, and auto picked it.

Run: ``python benchmarks/bench_stage2.py [--repeats 40] [--points 4] [--draws 4]``.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time
import warnings

import numpy as np
import torch
import torch.nn as nn

from flowguard.instability import (
    AUTO_TOLERANCE,
    PAPER_DELTA,
    DirectionalSensitivity,
    SensitivityResult,
    UnsafeStepWarning,
    relative_error,
)

M = 16
LATENT = 128


def _init(model: nn.Module, gain: float) -> nn.Module:
    # Variance-preserving init so that J = dv/dz is O(1), as in a trained velocity field
    # (PyTorch's default init shrinks the signal layer by layer and makes R tiny).
    g = torch.Generator().manual_seed(0)
    for mod in model.modules():
        if isinstance(mod, nn.Linear):
            with torch.no_grad():
                mod.weight.normal_(0.0, gain / math.sqrt(mod.in_features), generator=g)
                mod.bias.normal_(0.0, 0.1, generator=g)
    return model.eval()


def _time_column(u, z):
    return torch.as_tensor(u, dtype=z.dtype).reshape(-1, 1).expand(z.shape[0], 1)


class MLPField(nn.Module):
    """v(z, u, c): 4 hidden layers of 512, SiLU, condition c (B, 64)."""

    def __init__(self, width: int = 512, depth: int = 4, cdim: int = 64):
        super().__init__()
        layers, inp = [], LATENT + cdim + 1
        for _ in range(depth):
            layers += [nn.Linear(inp, width), nn.SiLU()]
            inp = width
        self.net = nn.Sequential(*layers, nn.Linear(inp, LATENT))

    def forward(self, z, u, c):
        return self.net(torch.cat([z, c, _time_column(u, z)], dim=-1))


class _Block(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.n1, self.n2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.proj = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.ff = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def forward(self, x):
        B, T, W = x.shape
        q, k, v = self.qkv(self.n1(x)).view(B, T, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(W // self.heads), dim=-1) @ v
        x = x + self.proj(att.transpose(1, 2).reshape(B, T, W))
        return x + self.ff(self.n2(x))


class TransformerField(nn.Module):
    """v(z, u, c): z (B, 128) as 8 tokens of 16, plus a text token c (B, 384); 4 layers, width 256."""

    def __init__(self, tokens: int = 8, width: int = 256, layers: int = 4, heads: int = 4, cdim: int = 384):
        super().__init__()
        self.tokens, self.ch = tokens, LATENT // tokens
        self.z_in, self.c_in, self.t_in = nn.Linear(self.ch, width), nn.Linear(cdim, width), nn.Linear(1, width)
        self.pos = nn.Parameter(0.02 * torch.randn(tokens + 1, width, generator=torch.Generator().manual_seed(1)))
        self.blocks = nn.ModuleList([_Block(width, heads) for _ in range(layers)])
        self.norm, self.out = nn.LayerNorm(width), nn.Linear(width, self.ch)

    def forward(self, z, u, c):
        B = z.shape[0]
        x = self.z_in(z.view(B, self.tokens, self.ch))
        ctx = (self.c_in(c) + self.t_in(_time_column(u, z)))[:, None]
        x = torch.cat([ctx, x], dim=1) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.out(self.norm(x[:, 1:])).reshape(B, LATENT)


def _reference(model64, z, u, c, probes):
    """g (1, M) and R from the full float64 Jacobian with the given (M, d) probes."""
    z64, c64 = z.double(), c.double()
    J = torch.autograd.functional.jacobian(lambda x: model64(x[None], u, c64)[0], z64[0])
    e = probes.double()
    e = e / e.norm(dim=1, keepdim=True)
    g = ((e @ J.T) * e).sum(1)
    return g.numpy()[None], float(g.std(unbiased=False))


def bench_field(name, model, cdim, repeats, points, draws):
    model64 = copy.deepcopy(model).double()
    gen = torch.Generator().manual_seed(123)
    u = 0.3
    rows = []

    # accuracy over several latents and probe draws, same probes for every method and the reference
    keys = ("jvp", "vjp", "forward-diff", "forward-diff (v given)", "central-diff", "forward-diff delta=1e-6")
    err = {k: [] for k in keys}  # relative error of R
    abs_err = {k: [] for k in keys}  # |R - R_ref|, to read against tau_stab = 5
    bound = {k: [] for k in keys}  # std(g - g_ref) / R_ref, what auto thresholds
    R_vals = []
    for _ in range(points):
        z = torch.randn(1, LATENT, generator=gen)
        c = torch.randn(1, cdim, generator=gen)
        with torch.no_grad():
            v = model(z, u, c)
        for _ in range(draws):
            probes = torch.randn(M, LATENT, generator=gen)
            g_ref, R_ref = _reference(model64, z, u, c, probes)
            R_vals.append(R_ref)
            ref = SensitivityResult(np.array([R_ref]), g_ref, g_ref.mean(1), "float64", 0, np.array([False]))
            for key in keys:
                meth = key.split(" ")[0]
                delta = PAPER_DELTA if "1e-6" in key else None
                ds = DirectionalSensitivity(model, M, meth, delta=delta, seed=0)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UnsafeStepWarning)
                    res = ds(z, u, c, probes=probes, v=v if "v given" in key else None)
                err[key].append(abs(res.R[0] - R_ref) / R_ref)
                abs_err[key].append(abs(res.R[0] - R_ref))
                bound[key].append(relative_error(res, ref))

    # timing on one latent, probes drawn inside as in real use, interleaved repeats
    z = torch.randn(1, LATENT, generator=gen)
    c = torch.randn(1, cdim, generator=gen)
    with torch.no_grad():
        v = model(z, u, c)
    est = {k: DirectionalSensitivity(model, M, k, seed=0) for k in ("jvp", "vjp", "forward-diff", "central-diff")}
    auto = DirectionalSensitivity(model, M, "auto", seed=0)
    auto_v = DirectionalSensitivity(model, M, "auto", seed=0)
    auto(z, u, c)  # first call calibrates
    auto_v(z, u, c, v=v)

    def batch(k):
        zz, cc = z.expand(k, LATENT).clone(), c.expand(k, cdim).clone()

        def run():
            with torch.no_grad():
                model(zz, u, cc)

        return run

    cases = {
        "plain forward (1 eval)": batch(1),
        f"floor: batched forward of {M} evals": batch(M),
        f"floor: batched forward of {M + 1} evals": batch(M + 1),
        f"floor: batched forward of {2 * M} evals": batch(2 * M),
        "jvp": lambda: est["jvp"](z, u, c),
        "vjp": lambda: est["vjp"](z, u, c),
        "forward-diff": lambda: est["forward-diff"](z, u, c),
        "forward-diff (v given)": lambda: est["forward-diff"](z, u, c, v=v),
        "central-diff": lambda: est["central-diff"](z, u, c),
        "auto": lambda: auto(z, u, c),
        "auto (v given)": lambda: auto_v(z, u, c, v=v),
    }
    times = {k: [] for k in cases}
    for fn in cases.values():  # warm-up
        fn()
    order = np.random.default_rng(0)
    for _ in range(repeats):
        for key in order.permutation(list(cases)):  # a fresh order each round: no case always follows jvp
            t0 = time.perf_counter()
            cases[key]()
            times[key].append(1e3 * (time.perf_counter() - t0))
    med = {k: statistics.median(t) for k, t in times.items()}
    best = {k: min(t) for k, t in times.items()}  # least disturbed run: readable on a busy machine
    plain = med["plain forward (1 eval)"]
    evals = {"jvp": M, "vjp": M, "forward-diff": M + 1, "forward-diff (v given)": M, "central-diff": 2 * M}
    floor = lambda key: med[f"floor: batched forward of {evals[key]} evals"]  # noqa: E731
    floor_best = lambda key: best[f"floor: batched forward of {evals[key]} evals"]  # noqa: E731
    picked = {"auto": auto.calibration_.method, "auto (v given)": auto_v.calibration_.method}
    as_key = lambda key: picked[key] + (" (v given)" if "v given" in key and picked[key] == "forward-diff" else "")  # noqa: E731
    for key in cases:
        base = as_key(key) if key.startswith("auto") else key
        label = f"{key} -> {picked[key]}" if key.startswith("auto") else key
        if base in evals:
            rows.append((label, med[key], med[key] / plain, med[key] / floor(base), best[key] / floor_best(base),
                         evals[base], max(err[base]), max(bound[base])))
        else:
            rows.append((label, med[key], med[key] / plain, None, None, None, None, None))
    paper = "forward-diff delta=1e-6"
    rows.append(("forward-diff delta=1e-6 (paper), accuracy only", None, None, None, None, M + 1, max(err[paper]),
                 max(bound[paper])))

    n = len(R_vals)
    print(f"\n### {name}\n\nbatch 1, M = {M}, one thread, times: median of {repeats} interleaved runs; "
          f"errors: max over {n} (latent, probe draw) pairs against a float64 Jacobian, "
          f"R_ref {min(R_vals):.3g} .. {max(R_vals):.3g}\n")
    print("| case | ms (median) | x plain forward | x own floor | x own floor, best runs | evals | rel. error of R | std(g-g_ref)/R |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    f = lambda x, fmt: "" if x is None else format(x, fmt)  # noqa: E731
    for label, ms, xp, xf, xb, ne, e, eb in rows:
        print(f"| {label} | {f(ms, '.3f')} | {f(xp, '.2f')} | {f(xf, '.2f')} | {f(xb, '.2f')} | {f(ne, 'd')} | {f(e, '.1e')} "
              f"| {f(eb, '.1e')} |")

    # the target: the fastest accurate method costs <= 1.15x its own floor, and auto picks it
    accurate = [m for m in ("jvp", "vjp", "forward-diff", "central-diff") if max(bound[m]) <= AUTO_TOLERANCE]
    fastest = min(accurate, key=lambda m: med[m])
    ratio = med[fastest] / floor(fastest)
    ratio_best = best[fastest] / floor_best(fastest)
    auto_cost = med["auto"] / med[fastest]
    print(f"\n- accurate (std(g-g_ref)/R <= {AUTO_TOLERANCE:g} everywhere): {', '.join(accurate)}; fastest: "
          f"{fastest}, {ratio:.2f}x one batched forward of its {evals[fastest]} evaluations "
          f"(best runs: {ratio_best:.2f}x; target <= 1.15: {'met' if ratio <= 1.15 else 'MISSED'})")
    print(f"- auto picked {picked['auto']} ({'the same' if picked['auto'] == fastest else 'not the same'}; "
          f"{auto_cost:.2f}x the fastest's time); its calibration errors: "
          + ", ".join(f"{k} {x:.1e}" for k, x in auto.calibration_.errors.items()))
    v_ratio = med["forward-diff (v given)"] / floor("forward-diff (v given)")
    print(f"- with v handed in: forward-diff makes {M} evaluations, {v_ratio:.2f}x one batched forward of them; "
          f"auto (v given) picked {picked['auto (v given)']}")
    print(f"- paper's delta = 1e-6 in float32: relative error of R up to {max(err[paper]):.2f} "
          f"(median {statistics.median(err[paper]):.2f}), |R - R_ref| up to {max(abs_err[paper]):.2f} "
          f"(median {statistics.median(abs_err[paper]):.2f}); default-step forward-diff {max(err['forward-diff']):.1e}, "
          f"central-diff {max(err['central-diff']):.1e}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--points", type=int, default=4, help="random latents for the accuracy columns")
    ap.add_argument("--draws", type=int, default=4, help="probe draws per latent for the accuracy columns")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    bench_field("MLP field (128-d latent, 4 x 512 SiLU)", _init(MLPField(), 1.7), 64, args.repeats, args.points, args.draws)
    bench_field("Transformer field (128-d latent as 8 tokens, 4 layers, width 256)", _init(TransformerField(), 1.0),
                384, args.repeats, args.points, args.draws)


if __name__ == "__main__":
    main()
