"""Printable marker sheets at true scale (PNG at a stated DPI and PDF), via matplotlib.

Every board or marker of a layout is drawn on A4 pages at its real size: the raster made by
OpenCV is placed in an axes whose extent in inches is the item's size in metres / 0.0254,
with nearest-neighbour interpolation, so the PDF carries it at exact scale and the PNG has
``dpi`` pixels per inch (its pHYs chunk says so). A 100 mm scale bar on every page lets the
printout be checked with a ruler.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sewtwin.calibration.layout import BoardSpec, MarkerLayout, aruco_dictionary
from sewtwin.errors import OutputError
from sewtwin.fileio import atomic_write

__all__ = ["item_image", "write_sheets", "A4_M"]

A4_M = (0.210, 0.297)
INCH = 0.0254


def item_image(item, dpi: float) -> tuple[np.ndarray, tuple[float, float]]:
    """Raster (h, w) uint8 of one board (with its margin) or marker (with a 2-bit quiet zone).

    Returns
    -------
    (ndarray, (width_m, height_m))
    """
    import cv2

    if isinstance(item, BoardSpec):
        w_m = item.size_m[0] + 2 * item.margin_m
        h_m = item.size_m[1] + 2 * item.margin_m
        px = (int(round(w_m / INCH * dpi)), int(round(h_m / INCH * dpi)))
        img = item.cv_board().generateImage(px, marginSize=int(round(item.margin_m / INCH * dpi)),
                                            borderBits=1)
        return img, (w_m, h_m)
    d = aruco_dictionary(item.dictionary)
    quiet = 2 * item.size_m / (d.markerSize + 2)
    side_px = int(round(item.size_m / INCH * dpi))
    img = cv2.aruco.generateImageMarker(d, item.id, side_px, borderBits=1)
    q = int(round(quiet / INCH * dpi))
    img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    s = item.size_m + 2 * quiet
    return img, (s, s)


def _label(item) -> str:
    if isinstance(item, BoardSpec):
        return (f"{item.name}: ChArUco {item.squares[0]}x{item.squares[1]}, square "
                f"{1000 * item.square_m:g} mm, marker {1000 * item.marker_m:g} mm, "
                f"{item.dictionary} ids {item.ids[0]}-{item.ids[-1]}")
    return f"marker {item.id} ({item.dictionary}), {1000 * item.size_m:g} mm"


def write_sheets(layout: MarkerLayout, out_dir, *, dpi: float = 300.0,
                 extra=()) -> list[Path]:
    """Write ``markers.pdf`` (all pages) and ``markers_pN.png`` per page into ``out_dir``.

    Parameters
    ----------
    layout : MarkerLayout
    out_dir : path-like
        Created if missing.
    dpi : float
        PNG resolution (pixels per inch); the PDF embeds rasters at this resolution too.
    extra : sequence of BoardSpec or MarkerSpec
        More items to print (e.g. the intrinsics board).

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    ValueError
        An item larger than an A4 page minus 10 mm margins.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create the folder: {e.strerror or e}", file=out,
                          field="--out") from None
    items = list(layout.boards) + list(layout.markers) + list(extra)
    margin, gap, label_h = 0.012, 0.010, 0.006
    pw, ph = A4_M
    # Shelf packing: items left to right in rows, rows top to bottom, pages as needed.
    pages: list[list] = [[]]
    top0 = margin
    bottom = ph - margin - 0.02          # room for the scale bar
    x, y, row_h = margin, top0, 0.0
    for it in items:
        img, (w_m, h_m) = item_image(it, dpi)
        if w_m > pw - 2 * margin and h_m <= pw - 2 * margin:
            img, (w_m, h_m) = np.ascontiguousarray(np.rot90(img)), (h_m, w_m)
        if w_m > pw - 2 * margin or h_m + label_h > bottom - top0:
            raise ValueError(f"Expected items that fit an A4 page, {_label(it)} is "
                             f"{1000 * w_m:.0f} x {1000 * h_m:.0f} mm")
        if x + w_m > pw - margin:
            x, y, row_h = margin, y + row_h + gap, 0.0
        if y + label_h + h_m > bottom:
            pages.append([])
            x, y, row_h = margin, top0, 0.0
        pages[-1].append((it, img, w_m, h_m, x, y))
        x += w_m + gap
        row_h = max(row_h, label_h + h_m)
    # Every file is written whole (temporary sibling, then renamed): all pages are drawn
    # into the PDF and PNG buffers first, so a failure leaves no partial sheet behind.
    import io

    written, pngs = [], []
    pdf_path = out / "markers.pdf"
    pdf_buf = io.BytesIO()
    with PdfPages(pdf_buf) as pdf:
        for n, page in enumerate(pages, start=1):
            fig = _page_figure(plt, page, n, len(pages), layout.name)
            pdf.savefig(fig)
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=dpi)
            pngs.append((out / f"markers_p{n}.png", buf.getvalue()))
            plt.close(fig)
    for path, data in [(pdf_path, pdf_buf.getvalue())] + pngs:
        try:
            with atomic_write(path, "wb") as f:
                f.write(data)
        except OSError as e:
            raise OutputError(f"cannot write: {e.strerror or e}", file=path,
                              field="--out") from None
        written.append(path)
    return written


def _page_figure(plt, page, n, n_pages, name):
    """One A4 page: the items at true size with labels and the 100 mm scale bar."""
    pw, ph = A4_M
    margin, label_h = 0.012, 0.006
    fig = plt.figure(figsize=(pw / INCH, ph / INCH))
    for it, img, w_m, h_m, x, y in page:
        top = y + label_h
        ax = fig.add_axes([x / pw, 1 - (top + h_m) / ph, w_m / pw, h_m / ph])
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
                  aspect="auto")
        ax.set_axis_off()
        fig.text(x / pw, 1 - (y + label_h * 0.8) / ph, _label(it), fontsize=5, wrap=True)
    # 100 mm scale bar with 10 mm ticks, bottom left of the page.
    bar = fig.add_axes([margin / pw, margin / ph, 0.100 / pw, 0.004 / ph])
    bar.set_xlim(0, 100)
    bar.set_ylim(0, 1)
    for k in range(10):
        bar.axvspan(10 * k, 10 * k + 10, color="k" if k % 2 == 0 else "w")
    bar.set_axis_off()
    fig.text(margin / pw + 0.105 / pw, margin / ph,
             f"100 mm: print at 100 % (no fit-to-page); page {n}/{n_pages}, {name}",
             fontsize=7)
    return fig
