"""Figures of a run: the paper's kinds of plots, drawn from a run's arrays with matplotlib (Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_tracking(
    path: Path,
    t: np.ndarray,
    q: np.ndarray,
    q_d: np.ndarray,
    title: str = "",
    labels: Sequence[str] | None = None,
) -> Path:
    """Joint angles against the reference (dashed), one panel per joint, error panel beneath."""
    plt = _pyplot()
    n_joint = q.shape[1]
    fig, axes = plt.subplots(n_joint + 1, 1, figsize=(9, 2.6 * (n_joint + 1)), sharex=True)
    for j in range(n_joint):
        ax = axes[j]
        ax.plot(t, q_d[:, j], "k--", lw=1.2, label=f"$q_{{{j + 1}d}}$ (desired)")
        ax.plot(t, q[:, j], lw=1.0, label=f"$q_{j + 1}$" + (f" {labels[j]}" if labels else ""))
        ax.set_ylabel("rad")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    error = q - q_d
    for j in range(n_joint):
        axes[-1].plot(t, error[:, j], lw=0.9, label=f"$e_{j + 1} = q_{j + 1} - q_{{{j + 1}d}}$")
    axes[-1].set_ylabel("error (rad)")
    axes[-1].set_xlabel("t (s)")
    axes[-1].legend(loc="upper right", fontsize=8)
    axes[-1].grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_torque(path: Path, t: np.ndarray, tau: np.ndarray, torque_limit_nm: float, title: str = "") -> Path:
    """Control inputs with the ±limit drawn."""
    plt = _pyplot()
    n_joint = tau.shape[1]
    fig, axes = plt.subplots(n_joint, 1, figsize=(9, 2.6 * n_joint), sharex=True, squeeze=False)
    for j in range(n_joint):
        ax = axes[j, 0]
        ax.plot(t, tau[:, j], lw=0.9, label=f"$u_{j + 1}$")
        for sign in (-1, 1):
            ax.axhline(sign * torque_limit_nm, color="r", ls=":", lw=1.0)
        ax.set_ylabel("N·m")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_series(
    path: Path, t: np.ndarray, series: Mapping[str, np.ndarray], ylabel: str, title: str = ""
) -> Path:
    """One panel per named (n_steps, k) array, every column drawn (e.g. Θ̂ components or norms)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(series), 1, figsize=(9, 2.6 * len(series)), sharex=True, squeeze=False)
    for ax, (name, values) in zip(axes[:, 0], series.items(), strict=True):
        values = np.asarray(values)
        if values.ndim == 1:
            values = values[:, None]
        ax.plot(t, values, lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
