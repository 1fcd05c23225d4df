"""One style for the committed figures: 800 px wide at README width, labelled axes with units, the
paper's value as a dashed line and the expert's as a dotted one.

    from plot_style import figure, reference_line, save
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

WIDTH_IN = 8.0  # x DPI = 800 px, the width a README renders at
DPI = 100
COLOURS = {"ME-IRL": "tab:red", "DAC": "tab:green", "CNN-AIRL": "tab:blue",
           "ME-IRL-H1": "tab:orange", "ME-IRL-GP10": "tab:purple", "DAC-GP10": "tab:olive"}
plt.rcParams.update({"font.size": 9, "axes.titlesize": 9, "legend.fontsize": 7, "axes.grid": True,
                     "grid.alpha": 0.3, "savefig.dpi": DPI})


def figure(n_panels: int, height_in: float = 3.2):
    """A row of n_panels axes spanning the README width."""
    fig, axes = plt.subplots(1, n_panels, figsize=(WIDTH_IN, height_in), squeeze=False)
    return fig, list(axes[0])


def band(ax, x, mean, std, label: str, colour: str | None = None):
    """Mean curve with a +-1 std band (the spread over seeds)."""
    line = ax.plot(x, mean, color=colour, lw=1.5, label=label)[0]
    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    return line.get_color()


def reference_line(ax, y: float, label: str, colour: str = "black", kind: str = "paper"):
    """A horizontal reference: the paper's number (dashed) or an expert / floor (dotted)."""
    ax.axhline(y, color=colour, ls="--" if kind == "paper" else ":", lw=1, label=label)


def save(fig, path: Path) -> None:
    """Write at DPI (the caller lays the figure out first)."""
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
