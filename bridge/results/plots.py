"""Figures of a run and of a comparison: the paper's kinds of plots, drawn with matplotlib (Agg).

Every function takes arrays (time on the simulation base, one column per joint), writes one PNG and
returns its path; ``fjr run`` and ``fjr compare`` both draw through here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

FIGURE_DPI = 100
PANEL_HEIGHT_IN = 2.2


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path, title: str) -> Path:
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    _pyplot().close(fig)
    return path


def plot_tracking(path: Path, t: np.ndarray, q: np.ndarray, q_d: np.ndarray, title: str = "") -> Path:
    """Joint angles against the reference (dashed), one panel per joint, the errors beneath."""
    plt = _pyplot()
    n = q.shape[1]
    fig, axes = plt.subplots(n + 1, 1, figsize=(8, PANEL_HEIGHT_IN * (n + 1)), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t, q_d[:, j], "k--", lw=1.2, label=f"$q_{{{j + 1}d}}$ (desired)")
        ax.plot(t, q[:, j], lw=1.0, label=f"$q_{j + 1}$")
        ax.set_ylabel("rad")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    error_ax = axes[n, 0]
    for j in range(n):
        error_ax.plot(t, q[:, j] - q_d[:, j], lw=0.9, label=f"$e_{j + 1} = q_{j + 1} - q_{{{j + 1}d}}$")
    error_ax.set_ylabel("error (rad)")
    error_ax.set_xlabel("t (s)")
    error_ax.legend(loc="upper right", fontsize=7)
    error_ax.grid(alpha=0.3)
    return _save(fig, path, title)


def plot_torque(
    path: Path, t: np.ndarray, tau: np.ndarray, torque_limit_nm: float, title: str = "", label: str = "u"
) -> Path:
    """Torque per joint with the ±limit drawn (the axis is capped at 4× the limit if it runs away)."""
    plt = _pyplot()
    n = tau.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(8, PANEL_HEIGHT_IN * n), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t, tau[:, j], lw=0.8, label=f"${label}_{j + 1}$")
        for sign in (-1, 1):
            ax.axhline(sign * torque_limit_nm, color="r", ls=":", lw=1.0)
        ax.set_ylabel("N·m")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
        finite = tau[:, j][np.isfinite(tau[:, j])]
        if len(finite) and float(np.max(np.abs(finite))) > 4 * torque_limit_nm:
            ax.set_ylim(-4 * torque_limit_nm, 4 * torque_limit_nm)
    axes[-1, 0].set_xlabel("t (s)")
    return _save(fig, path, title)


def plot_theta(
    path: Path, t: np.ndarray, theta1: np.ndarray, theta2: np.ndarray, norms: bool, title: str = ""
) -> Path:
    """Θ̂ per subsystem and joint: every weight (BSS, the paper's Θ̂ figures) or ‖Θ̂‖ (``norms``)."""
    plt = _pyplot()
    n = theta1.shape[1] if theta1.ndim == 3 else 0
    fig, axes = plt.subplots(2, max(n, 1), figsize=(8, 4.4), sharex=True, squeeze=False)
    for row, (name, theta) in enumerate((("1", theta1), ("2", theta2))):
        for j in range(n):
            ax = axes[row, j]
            if len(theta) == 0:
                continue
            if norms:
                ax.plot(t, np.linalg.norm(theta[:, j, :], axis=1), lw=0.9)
                ax.set_title(
                    f"$\\|\\hat\\Theta_{{{name}{j + 1}}}\\|$ (subsystem {name}, joint {j + 1})", fontsize=8
                )
            else:
                ax.plot(t, theta[:, j, :], lw=0.7)
                ax.set_title(f"$\\hat\\Theta_{{{name}{j + 1}}}$: {theta.shape[2]} weights", fontsize=8)
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("t (s)")
    return _save(fig, path, title)


def plot_error_compare(
    path: Path, errors: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str = ""
) -> Path:
    """Tracking errors of several runs (name → (t, e)) on one axis per joint."""
    plt = _pyplot()
    n = max((e.shape[1] for _t, e in errors.values()), default=1)
    fig, axes = plt.subplots(n, 1, figsize=(8, PANEL_HEIGHT_IN * n), sharex=True, squeeze=False)
    for name, (t, error) in errors.items():
        for j in range(error.shape[1]):
            axes[j, 0].plot(t, error[:, j], lw=0.8, label=name)
    for j in range(n):
        axes[j, 0].set_ylabel(f"$e_{j + 1}$ (rad)")
        axes[j, 0].grid(alpha=0.3)
        axes[j, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("t (s)")
    return _save(fig, path, title)
