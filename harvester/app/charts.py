"""The one place that makes and writes PNG figures (matplotlib, headless ``Agg``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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
