"""The report's figures: matplotlib drawings of numbers the data stage computed, saved as PNG.

Nothing here runs a simulator or reads an input file; every function takes the values it plots.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.table import atomic_write

#: Figure size, inches, and resolution, dots per inch: 800×450 px reads on a laptop screen.
FIG_SIZE = (8.0, 4.5)
FIG_DPI = 100


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    from matplotlib import pyplot as plt

    return plt


def readable(path: Path) -> None:
    """Give ``path`` the permissions of a normally created file (atomic_write's temp is 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def save(fig, path: Path) -> None:
    """Write a matplotlib figure as PNG atomically, then close it."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    readable(path)
    _pyplot().close(fig)


def time_series(style: str, series: dict[str, pd.DataFrame], path: Path) -> None:
    """Speed, gap and distance against time, one line per source (``series``: frames indexed by
    time since the episode's start, s, with columns speed, gap, distance)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 4.0), dpi=FIG_DPI)
    for source, frame in series.items():
        dashed = source.startswith("expert") or source == "demonstrations"
        for ax, key in zip(axes, ("speed", "gap", "distance")):
            ax.plot(frame.index, frame[key], label=source, linestyle="--" if dashed else "-")
    for ax, label in zip(axes, ("speed (m/s)", "gap to leader (m)", "distance travelled (m)")):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(f"{style}: mean over the style's episodes")
    fig.tight_layout()
    save(fig, path)


def embedding(xy: np.ndarray, driver_ids: list[str], styles: list[str], explained: np.ndarray, path: Path) -> None:
    """The drivers' style vectors on two principal components (``xy``, one row per driver)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIG_SIZE, dpi=FIG_DPI)
    for style in sorted(set(styles)):
        mask = np.array([s == style for s in styles])
        ax.scatter(xy[mask, 0], xy[mask, 1], label=style or "(no style)", s=50)
    for (x, y), d in zip(xy, driver_ids):
        ax.annotate(d, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlabel(f"PC1 of the style vectors ({100 * explained[0]:.1f} % of variance)")
    ax.set_ylabel(f"PC2 ({100 * explained[1]:.1f} % of variance)")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    ax.set_title("Style embedding: one point per driver")
    fig.tight_layout()
    save(fig, path)


def parameters_per_style(values: dict[str, dict[str, list[float]]], headers: dict[str, str], path: Path) -> None:
    """One panel per parameter (``values[key][style]``: one value per driver), labelled ``headers[key]``."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(12.0, 6.5), dpi=FIG_DPI)
    for ax, (key, per_style) in zip(axes.flat, values.items()):
        styles = list(per_style)
        for i, style in enumerate(styles):
            v = per_style[style]
            ax.scatter(np.full(len(v), i) + np.linspace(-0.08, 0.08, len(v)), v, label=style, s=30)
        ax.set_xticks(range(len(styles)), styles, fontsize=8)
        ax.set_ylabel(headers[key])
        ax.grid(alpha=0.3)
    axes.flat[0].legend(loc="best", fontsize="small")
    fig.suptitle("Fitted IDM parameters per style, one point per driver")
    fig.tight_layout()
    save(fig, path)


def spacing_panels(panels: list[tuple[str, pd.DataFrame, dict[str, pd.DataFrame]]], path: Path) -> None:
    """Observed against simulated spacing under leader replay, one panel per driver:
    ``(title, observed, {label: simulated})``, each frame with columns ``t`` (s) and ``gap`` (m)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(8.0, 2.6 * len(panels) + 0.6), dpi=FIG_DPI, squeeze=False)
    for ax, (title, observed, simulated) in zip(axes[:, 0], panels):
        for label, frame in simulated.items():
            ax.plot(frame["t"], frame["gap"], label=label, linewidth=2.5, alpha=0.7)
        ax.plot(observed["t"], observed["gap"], label="observed", linestyle="--", color="black", linewidth=1.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("spacing (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    save(fig, path)
