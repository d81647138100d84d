"""``pipelines.mpl_backend``: the report's one look for an axis, on the Agg backend."""

from __future__ import annotations

from pipelines.mpl_backend import label_axes, pyplot, save_figure


def test_label_axes_labels_titles_grids_and_adds_the_legend(tmp_path):
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0.0, 1.0], [0.0, 2.0], label="base")
    label_axes(ax, "time [s]", "position [m]", "A title")
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) == (
        "time [s]",
        "position [m]",
        "A title",
    )
    assert all(line.get_visible() for line in ax.get_xgridlines())
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["base"]
    assert legend.get_texts()[0].get_fontsize() == 8
    path = save_figure(fig, tmp_path / "a.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_label_axes_without_a_title_keeps_none():
    fig, ax = pyplot().subplots()
    ax.plot([0, 1], [0, 1], label="x")
    label_axes(ax, "x [m]", "y [m]")
    assert ax.get_title() == ""
    pyplot().close(fig)
