"""Figures of the reference generator that only the SafeFlow reproduction needs.

Moved out of ``flowguard.plots`` (the library draws only what any generator's
evaluation shows): the training loss curves of ``train.py`` and the paper's
physics graphs of ``benchmarks/bench_generator.py``.

    from examples.safeflow.paper_plots import plot_safeflow_loss_curves, plot_physics_graphs
"""

from __future__ import annotations

from pathlib import Path



from flowguard.plots import pyplot as _pyplot, save_figure as _save  # noqa: E402  (the library's figure helpers)

def plot_safeflow_loss_curves(curves, path, title="SafeFlow training") -> Path:
    """One panel per stage: training loss (thin) and validation loss (dots), log scale.

    Args:
        curves: {stage: (train_losses (N,), [(step, val_loss), ...])}.
    """
    plt = _pyplot()
    import numpy as np

    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3), squeeze=False)
    for ax, (name, (train, val)) in zip(axes[0], curves.items()):
        train = np.asarray(train, float)
        k = max(1, len(train) // 200)
        smooth = np.convolve(train, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(len(smooth)) + k - 1, smooth, lw=0.8, label="train")
        if val:
            s, v = zip(*val)
            ax.plot(s, v, "o-", ms=3, label="val")
        ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path, dpi=90)


def plot_physics_graphs(series, fps, path, title="Generator physics over a rollout") -> Path:
    """Peak joint acceleration and CoM speed over time for several generator variants
    (the SafeFlow paper's physics graphs).

    Args:
        series: {variant: {"joint_acc": (T,) rad/s^2, "com_vel": (T,) m/s}}.
        fps: frames per second of the series.
    """
    plt = _pyplot()
    import numpy as np

    fig, axes = plt.subplots(2, 1, figsize=(7, 4.2), sharex=True)
    for name, s in series.items():
        t = np.arange(len(s["joint_acc"])) / fps
        axes[0].plot(t, s["joint_acc"], lw=0.8, label=name)
        axes[1].plot(np.arange(len(s["com_vel"])) / fps, s["com_vel"], lw=0.8, label=name)
    axes[0].set_ylabel("max |joint acc| (rad/s²)")
    axes[1].set_ylabel("CoM speed (m/s)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path, dpi=80)
