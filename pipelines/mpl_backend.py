"""Matplotlib for the pipeline's PNGs: the headless backend, one look for an axis and one
way to save a figure."""

from __future__ import annotations

from pathlib import Path

__all__ = ["label_axes", "pyplot", "save_figure"]


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display; imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def label_axes(ax, xlabel: str, ylabel: str, title: str | None = None) -> None:
    """The report's look of one axis: labels (with units), title, a light grid, a legend.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        An axis whose lines are drawn (those with a label make the legend).
    xlabel, ylabel : str
        Axis labels, the unit in brackets (``"time [s]"``).
    title : str, optional
        The axis title.
    """
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title is not None:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write ``fig`` to ``path`` (PNG at 100 dpi) and close it; the path."""
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    pyplot().close(fig)
    return path
