"""What the coordinated-motion benches share: the example cells and saving a figure."""

from __future__ import annotations

from pathlib import Path

from sewtwin.cell import BUILTIN_HAT
from sewtwin.fileio import atomic_write

#: The example cells by the name the benches' ``--cell(s)`` options take.
CELLS = {"hat": BUILTIN_HAT, "tilt_rotate": BUILTIN_HAT.with_name("tilt_rotate.yaml")}


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` (whole or absent), creating its folder; close it."""
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return path
