"""The one place that makes and writes PNG figures (matplotlib, headless ``Agg``), and the
success-rate bars they share (with their 95 % intervals)."""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from harvester.app.stats import wilson
from harvester.errors import DataError


@contextmanager
def png_figure(path: str | Path, figsize: tuple[float, float], dpi: int = 100) -> Iterator[Any]:
    """A matplotlib figure that is laid out and written to ``path`` as PNG when the block
    ends without an error, and closed either way; a file that cannot be written is a
    :class:`~harvester.errors.DataError` naming it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=figsize, dpi=dpi)
    try:
        yield fig
        fig.tight_layout()
        try:
            fig.savefig(Path(path), format="png")
        except OSError as exc:
            raise DataError(f"{path}: cannot write the picture: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def png_bytes(draw: Callable[[Path], Any]) -> bytes:
    """The PNG that ``draw(path)`` writes (to a temporary file), as bytes: for pictures
    embedded in a page rather than written beside it."""
    with tempfile.TemporaryDirectory(prefix="harvester-png-") as tmp:
        path = Path(tmp) / "figure.png"
        draw(path)
        return path.read_bytes()


def rate_bars(
    ax: Any,
    xs: Sequence[float],
    counts: Sequence[tuple[int, int]],
    width: float,
    *,
    colour: str | Sequence[str],
    label: str | None = None,
    fontsize: float = 8,
) -> None:
    """Success-rate bars (percent) at ``xs`` from ``(successes, attempts)``: each with its
    95 % Wilson interval as an error bar, the rate above it and the number of attempts it
    stands on (``n``) at its foot; a bar without attempts is empty and says only ``n=0``."""
    heights, err_lo, err_hi = [], [], []
    for k, n in counts:
        ci = wilson(k, n)
        p = 100 * k / n if n else 0.0
        heights.append(p)
        err_lo.append(0.0 if ci is None else p - 100 * ci[0])
        err_hi.append(0.0 if ci is None else 100 * ci[1] - p)
    bars = ax.bar(xs, heights, width, label=label, color=colour,
                  yerr=[err_lo, err_hi], error_kw={"ecolor": "#333333", "capsize": 3, "lw": 1})
    narrow = width < 0.3
    for bar, (_, n), p, up in zip(bars, counts, heights, err_hi, strict=True):
        x = bar.get_x() + bar.get_width() / 2
        if n:
            ax.annotate(f"{p:.0f} %" if narrow else f"{p:.1f} %", (x, p + up + 1),
                        ha="center", va="bottom", fontsize=fontsize)
        inside = p > (16 if narrow else 8)
        ax.annotate(f"n={n}", (x, 1.5), ha="center", va="bottom", fontsize=fontsize - 1,
                    rotation=90 if narrow else 0, color="white" if inside else "#333333")
