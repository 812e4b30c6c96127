"""Printable tag sheets at true scale: PNG pages that carry their DPI, and one PDF of them all.

Each tag is drawn with its 1-cell white quiet zone, its id and size written under it,
and every page has a 100 mm scale bar to check the printer did not scale.  Print at 100 %
("actual size"); measure the bar.  Pixel size = 25.4 / dpi mm, so a tag's black square spans
``size_mm * dpi / 25.4`` pixels (cell edges rounded to whole pixels).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, MparError
from .fileio import atomic_write_bytes
from .tags import CELLS_BLACK, TagLayout, tag_cells

PAGES_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "LETTER": (215.9, 279.4)}
MARGIN_MM = 12.0
LABEL_MM = 9.0
SCALE_BAR_MM = 100.0


def _px(mm: float, dpi: int) -> int:
    return int(round(mm * dpi / 25.4))


def _draw_tag(page: np.ndarray, tag_id: int, size_mm: float, x0_mm: float, y0_mm: float, dpi: int) -> None:
    """Tag with its quiet zone, top-left corner of the quiet zone at (x0, y0) mm from the page's."""
    cells = tag_cells(tag_id)  # 8 x 8, 0 = ink
    cell_mm = size_mm / CELLS_BLACK
    ox, oy = x0_mm + cell_mm, y0_mm + cell_mm  # black square's top-left
    edges_x = [_px(ox + i * cell_mm, dpi) for i in range(CELLS_BLACK + 1)]
    edges_y = [_px(oy + i * cell_mm, dpi) for i in range(CELLS_BLACK + 1)]
    for r in range(CELLS_BLACK):
        for c in range(CELLS_BLACK):
            if cells[r, c] < 128:
                page[edges_y[r] : edges_y[r + 1], edges_x[c] : edges_x[c + 1]] = 0
    outer = _px(x0_mm, dpi), _px(y0_mm, dpi), _px(x0_mm + 10 * cell_mm, dpi), _px(y0_mm + 10 * cell_mm, dpi)
    cv2.rectangle(page, outer[:2], outer[2:], 200, 1)  # light cut line around the quiet zone
    label = f"tag36h11 id {tag_id}  {size_mm:g} mm"
    _text(
        page,
        label,
        (_px(x0_mm + cell_mm, dpi), _px(y0_mm + size_mm + 2 * cell_mm + LABEL_MM * 0.7, dpi)),
        dpi,
    )


def _text(page: np.ndarray, text: str, org_px: tuple[int, int], dpi: int, height_mm: float = 3.5) -> None:
    scale = _px(height_mm, dpi) / 22.0  # Hershey simplex is ~22 px tall at scale 1
    cv2.putText(
        page, text, org_px, cv2.FONT_HERSHEY_SIMPLEX, scale, 0, max(1, int(round(scale * 1.5))), cv2.LINE_AA
    )


def _scale_bar(page: np.ndarray, dpi: int, page_h_mm: float) -> None:
    x0, y = MARGIN_MM, page_h_mm - MARGIN_MM * 0.6
    h = _px(2.0, dpi)
    xa, xb, yp = _px(x0, dpi), _px(x0 + SCALE_BAR_MM, dpi), _px(y, dpi)
    page[yp - h : yp, xa:xb] = 0
    for k in range(11):  # 10 mm ticks
        xt = _px(x0 + 10.0 * k, dpi)
        page[yp - 2 * h : yp, max(xt - 1, 0) : xt + 1] = 0
    _text(page, f"{SCALE_BAR_MM:g} mm  (print at 100 %, {dpi} dpi)", (xb + _px(3, dpi), yp), dpi, 3.0)


def _pack(layout: TagLayout, page: str) -> list[list[tuple]]:
    """Where each tag goes: per page, ``(tag, x_mm, y_mm)`` of its box's top-left, rows in id order."""
    if page not in PAGES_MM:
        raise ConfigError(f"page {page!r} is not one of {sorted(PAGES_MM)}")
    if not layout.tags:
        raise ConfigError("no tags to print")
    pw, ph = PAGES_MM[page]
    usable_w, usable_h = pw - 2 * MARGIN_MM, ph - 2 * MARGIN_MM - 8.0  # room for the scale bar
    pages: list[list[tuple]] = []
    x, y, row_h = MARGIN_MM, MARGIN_MM, 0.0
    for tag in sorted(layout.tags, key=lambda t: t.id):
        box_w = tag.size_mm * (CELLS_BLACK + 2) / CELLS_BLACK
        box_h = box_w + LABEL_MM
        if box_w > usable_w or box_h > usable_h:
            raise ConfigError(
                f"tag {tag.id} ({tag.size_mm:g} mm) does not fit on a {page} page; choose a larger page"
            )
        if pages and x + box_w > MARGIN_MM + usable_w:
            x, y, row_h = MARGIN_MM, y + row_h + 4.0, 0.0
        if not pages or y + box_h > MARGIN_MM + usable_h:
            pages.append([])
            x, y, row_h = MARGIN_MM, MARGIN_MM, 0.0
        pages[-1].append((tag, x, y))
        x += box_w + 4.0
        row_h = max(row_h, box_h)
    return pages


def compose_pages(
    layout: TagLayout,
    page: str = "A4",
    dpi: int = 300,
    progress: Callable[[int, int], None] | None = None,
) -> list[np.ndarray]:
    """Grey uint8 pages (white paper), tags packed in rows in id order; ``progress(done, total)``
    after each tag drawn (``total`` = the number of tags)."""
    packed = _pack(layout, page)
    pw, ph = PAGES_MM[page]
    total = sum(len(p) for p in packed)
    pages, done = [], 0
    for boxes in packed:
        cur = np.full((_px(ph, dpi), _px(pw, dpi)), 255, np.uint8)
        _scale_bar(cur, dpi, ph)
        pages.append(cur)
        for tag, x, y in boxes:
            _draw_tag(cur, tag.id, tag.size_mm, x, y, dpi)
            done += 1
            if progress is not None:
                progress(done, total)
    return pages


def png_with_dpi(image: np.ndarray, dpi: int) -> bytes:
    """PNG bytes with a pHYs chunk (pixels per metre), so viewers and printers know the scale."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise MparError("cannot encode the tag sheet as PNG")
    data = buf.tobytes()
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_ihdr = 8 + 8 + 13 + 4  # signature, IHDR length+type, IHDR data, CRC
    return data[:end_ihdr] + chunk + data[end_ihdr:]


def png_dpi(data: bytes) -> float | None:
    """The DPI a PNG's pHYs chunk states (None when it has none)."""
    i = data.find(b"pHYs")
    if i < 0:
        return None
    ppx, _, unit = struct.unpack(">IIB", data[i + 4 : i + 13])
    return ppx * 0.0254 if unit == 1 else None


def pdf_bytes(pages: list[np.ndarray], dpi: int) -> bytes:
    """A PDF with one grey image per page, each page exactly the image's physical size."""
    objs: list[bytes] = []
    kids = []
    for img in pages:
        h, w = img.shape
        stream = zlib.compress(np.ascontiguousarray(img).tobytes(), 6)
        img_no, content_no, page_no = len(objs) + 3, len(objs) + 4, len(objs) + 5
        wpt, hpt = w * 72.0 / dpi, h * 72.0 / dpi
        objs.append(
            b"<< /Type /XObject /Subtype /Image /Width %d /Height %d /ColorSpace /DeviceGray "
            b"/BitsPerComponent 8 /Filter /FlateDecode /Length %d >>\nstream\n"
            % (w, h, len(stream))
            + stream
            + b"\nendstream"
        )
        content = b"q %.4f 0 0 %.4f 0 0 cm /Im0 Do Q" % (wpt, hpt)
        objs.append(b"<< /Length %d >>\nstream\n" % len(content) + content + b"\nendstream")
        objs.append(
            b"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 %.4f %.4f] /Resources << /XObject << /Im0 %d 0 R >> >> "
            b"/Contents %d 0 R >>" % (wpt, hpt, img_no, content_no)
        )
        kids.append(page_no)
    head = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [%s] /Count %d >>" % (b" ".join(b"%d 0 R" % k for k in kids), len(kids)),
    ]
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for n, body in enumerate(head + objs, start=1):
        offsets.append(len(out))
        out += b"%d 0 obj\n" % n + body + b"\nendobj\n"
    xref = len(out)
    out += b"xref\n0 %d\n0000000000 65535 f \n" % (len(offsets) + 1)
    out += b"".join(b"%010d 00000 n \n" % o for o in offsets)
    out += b"trailer\n<< /Size %d /Root 1 0 R >>\nstartxref\n%d\n%%%%EOF\n" % (len(offsets) + 1, xref)
    return bytes(out)


def write_sheets(
    layout: TagLayout,
    out_dir: str | Path,
    page: str = "A4",
    dpi: int = 300,
    pdf: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Write ``tags_page_NN.png`` (and ``tags.pdf``) into ``out_dir``; returns the paths written.

    ``progress(done, total)``: after each tag drawn and each file written (``total`` = tags +
    pages + the PDF, known from the start).
    """
    n_tags = len(layout.tags)
    n_pages = len(_pack(layout, page))
    total = n_tags + n_pages + (1 if pdf else 0)

    def step(done: int) -> None:
        if progress is not None:
            progress(done, total)

    pages = compose_pages(layout, page, dpi, progress=lambda done, _n: step(done))
    out_dir = Path(out_dir)
    paths = []
    for i, img in enumerate(pages, start=1):
        paths.append(atomic_write_bytes(out_dir / f"tags_page_{i:02d}.png", png_with_dpi(img, dpi)))
        step(n_tags + i)
    if pdf:
        paths.append(atomic_write_bytes(out_dir / "tags.pdf", pdf_bytes(pages, dpi)))
        step(total)
    return paths
