"""Why does the generator lose its text? Measurements on a checkpoint (prints a report).

    python -m examples.safeflow.diagnose [--checkpoint PATH]

1. text vs history: at fixed noise, how much the velocity changes when the text is swapped or
   nulled, against when the history is swapped (u = 0, the only time NFE 1 evaluates);
2. the start: distance of ``initial_history()`` (normalised features) to the nearest training
   history, against the typical nearest-neighbour distance between training histories;
3. the shortcut: how well two history frames identify the clip (1-NN, time-split), so a
   clip-level label is predictable without the text;
4. root drift: mean root xy delta (m/frame) the model produces for "stand" from the start,
   and the VAE's reconstruction bias on the root deltas of quiet windows;
5. exposure bias: distance of streamed (own-rollout) histories to the nearest training history.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--windows", type=int, default=2000)
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    from flowguard.encoders import get_encoder

    from . import load_pretrained
    from .data import load_clips, make_windows
    from .features import history_features
    from .rollout import stream

    gen = load_pretrained("reflow", checkpoint=args.checkpoint)
    model, kin = gen.model, gen.kin
    clips = load_clips(kin=kin)
    win = make_windows(clips, kin)
    fn = (torch.from_numpy(win.feat) - model.feat_mean) / model.feat_std
    enc = get_encoder("minilm")
    rng = np.random.default_rng(0)
    idx = rng.choice(len(fn), args.windows, replace=False)
    hist = fn[idx, :2]
    words = ["walk forward", "squat down", "stand still", "jump forward", "kick with the right leg"]
    E = torch.tensor(np.asarray(enc.encode(words)), dtype=torch.float32)
    z = torch.randn(len(idx), model.config["latent_dim"])
    u = torch.zeros(len(idx))
    print("## 1. text vs history (u = 0, same z; mean |dv| / mean |v|)")
    for name, net in (("flow", model.flow), ("reflow", model.reflow)):
        with torch.no_grad():
            vs = [net(z, u, hist, E[k].expand(len(idx), -1)) for k in range(len(words))]
            vnull = net(z, u, hist, E[0].expand(len(idx), -1), torch.zeros(len(idx), dtype=torch.bool))
            perm = torch.randperm(len(idx))
            vh = net(z, u, hist[perm], E[0].expand(len(idx), -1))
        norm = vs[0].norm(dim=1).mean().item()
        d_text = np.mean([(vs[0] - vs[k]).norm(dim=1).mean().item() for k in range(1, len(words))])
        d_null = (vs[0] - vnull).norm(dim=1).mean().item()
        d_hist = (vs[0] - vh).norm(dim=1).mean().item()
        print(f"{name}: |v| {norm:.2f}; text swap {d_text:.3f} ({d_text / norm:.1%}), text->null {d_null:.3f} "
              f"({d_null / norm:.1%}), history swap {d_hist:.3f} ({d_hist / norm:.1%})")

    print("\n## 2. the standing start")
    h0 = gen.initial_history()
    f0 = (torch.from_numpy(history_features(kin, h0.joint_pos, h0.root_pos, h0.root_quat_wxyz, 50.0))
          - model.feat_mean) / model.feat_std
    H = fn[:, :2].reshape(len(fn), -1)
    d0 = (H - f0.reshape(1, -1)).norm(dim=1)
    sub = H[idx[:500]]
    dd = torch.cdist(sub, H)
    dd[dd < 1e-6] = float("inf")
    print(f"initial_history -> nearest training history: {d0.min().item():.2f} (normalised units); "
          f"median training NN distance {dd.min(1).values.median().item():.2f}")
    st = torch.from_numpy(win.stand)
    print(f"nearest stand window: {d0[st].min().item():.2f}; pose terms: joint-angle part "
          f"{(H[st][:, 66:89] - f0.reshape(-1)[66:89]).norm(dim=1).min().item():.2f}, height "
          f"{((H[st][:, 63] - f0.reshape(-1)[63]).abs().min().item()):.2f} std")

    print("\n## 3. two history frames identify the clip")
    Xtr, ytr, Xte, yte = [], [], [], []
    for c in np.unique(win.clip_ids):
        rows = np.where(win.clip_ids == c)[0]
        cut = int(0.7 * len(rows))
        Xtr.append(H[rows[:cut]])
        ytr.append(win.clip_ids[rows[:cut]])
        Xte.append(H[rows[cut + 10:]])
        yte.append(win.clip_ids[rows[cut + 10:]])
    Xtr, Xte = torch.cat(Xtr), torch.cat(Xte)
    ytr, yte = np.concatenate(ytr), np.concatenate(yte)
    nn_ = torch.cdist(Xte, Xtr).argmin(1).numpy()
    acc_clip = (ytr[nn_] == yte).mean()
    act = np.array([clips[c].action for c in range(len(clips))])
    acc_act = (act[ytr[nn_]] == act[yte]).mean()
    print(f"1-NN on 2 history frames (later 30 % of each clip vs earlier 70 %): clip {acc_clip:.1%}, "
          f"action {acc_act:.1%} (chance {1 / len(clips):.1%} / {1 / len(set(act)):.1%})")
    print(f"windows labelled stand: {win.stand.mean():.1%}; windows whose history is quiet but future moves "
          f"(onsets): {int(((~win.stand) & _quiet_hist(win)).sum())}")

    print("\n## 4. root drift")
    e_stand = torch.tensor(np.asarray(enc.encode(["stand"]))[0])
    for variant in ("flow", "reflow"):
        g = load_pretrained(variant, checkpoint=args.checkpoint)
        seg = stream(g, e_stand.numpy(), 500, seed=0)
        d = np.diff(seg.root_pos, axis=0)
        print(f"{variant} 'stand' 10 s: drift {np.linalg.norm(seg.root_pos[-1, :2] - seg.root_pos[0, :2]):.2f} m, "
              f"mean |dxy| {1e3 * np.linalg.norm(d[:, :2], axis=1).mean():.2f} mm/frame, "
              f"height {seg.root_pos[0, 2]:.3f} -> {seg.root_pos[-1, 2]:.3f} m")
    with torch.no_grad():
        q = fn[st]
        mu, _ = model.vae.encode(q)
        rec = model.vae.decode(q[:, :2], mu)
        bias = ((rec - q[:, 2:]) * model.feat_std)[..., 5:7].mean((0, 1))
    print(f"feature std of root dx, dy: {1e3 * model.feat_std[5].item():.2f}, {1e3 * model.feat_std[6].item():.2f} "
          f"mm/frame; VAE reconstruction bias on quiet windows {1e3 * bias[0].item():.3f}, "
          f"{1e3 * bias[1].item():.3f} mm/frame; true quiet-window mean "
          f"{1e3 * win.feat[win.stand][:, 2:, 5].mean():.3f}, {1e3 * win.feat[win.stand][:, 2:, 6].mean():.3f}")

    print("\n## 5. exposure bias (own streamed histories vs training histories)")
    for p in ("walk forward", "squat down"):
        e = np.asarray(enc.encode([p]))[0]
        seg = stream(gen, e, 300, seed=0)
        fs = []
        for s in range(2, 300, 8):
            f = history_features(kin, seg.joint_pos[s - 2:s], seg.root_pos[s - 2:s], seg.root_quat_wxyz[s - 2:s], 50.0)
            fs.append(((torch.from_numpy(f) - model.feat_mean) / model.feat_std).reshape(-1))
        dr = torch.cdist(torch.stack(fs), H).min(1).values
        print(f"'{p}': streamed history -> nearest training history, median {dr.median().item():.2f}, "
              f"90th pct {dr.quantile(0.9).item():.2f} (training NN median {dd.min(1).values.median().item():.2f})")
    return 0


def _quiet_hist(win) -> np.ndarray:
    v = np.abs(win.feat[:, :2, 33:56]).mean((1, 2)) * 50
    r = np.linalg.norm(win.feat[:, :2, 5:7], axis=-1).mean(1) * 50
    return (v < 0.25) & (r < 0.08)


if __name__ == "__main__":
    raise SystemExit(main())
