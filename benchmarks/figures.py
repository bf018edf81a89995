"""The benchmarks' figures: lines of rates against a size, bars of costs; saved atomically as PNG."""
import contextlib


@contextlib.contextmanager
def _axes(path, size):
    """A figure of `size` inches with one axes, saved to path on leaving (microsim.io.save_figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from microsim.io import save_figure

    fig, ax = plt.subplots(figsize=size)
    try:
        yield ax
        save_figure(fig, path)
    finally:
        plt.close(fig)


def line_plot(path, series, xlabel, ylabel, title, logx=True, logy=False):
    """series: [(label, xs, ys), ...] drawn as marked lines."""
    with _axes(path, (6.4, 4.0)) as ax:
        for label, xs, ys in series:
            pts = [(x, y) for x, y in zip(xs, ys) if y is not None and y == y]
            if pts:
                ax.plot(*zip(*pts), marker="o", ms=3, label=label)
        if logx:
            ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.set_ylim(bottom=0 if not logy else None)
        if series:
            ax.legend(fontsize=7)


def bar_plot(path, names, values, ylabel, title):
    """One labelled bar per name, its value written above it with 1 decimal."""
    with _axes(path, (6.4, 3.6)) as ax:
        ax.bar(names, values, color="tab:blue")
        for i, v in enumerate(values):
            ax.text(i, v, f"{v:.1f}", ha="center", va="bottom", fontsize=8)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
