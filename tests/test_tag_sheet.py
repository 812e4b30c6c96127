"""mpar_addon.tag_sheet: printable tag pages at true scale (PNG with its DPI, PDF of true size)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.tag_sheet import compose_pages, pdf_bytes, png_dpi, png_with_dpi, write_sheets
from mpar_addon.tags import TagLayout


def test_pdf_page_is_true_size():
    layout = TagLayout.grid(1, 1, 100.0, 80.0)
    pdf = pdf_bytes(compose_pages(layout, "A4", 150), 150)
    box = pdf[pdf.index(b"/MediaBox") :].split(b"]")[0]
    w_pt, h_pt = (float(v) for v in box.split(b"[")[1].split()[2:])
    assert w_pt / 72 * 25.4 == pytest.approx(210.0, abs=0.2)
    assert h_pt / 72 * 25.4 == pytest.approx(297.0, abs=0.2)


def test_png_carries_its_dpi_and_the_tags_are_true_size(tmp_path):
    layout = TagLayout.grid(2, 1, 200.0, 120.0)
    pages = compose_pages(layout, "A4", 300)
    data = png_with_dpi(pages[0], 300)
    assert png_dpi(data) == pytest.approx(300.0, abs=0.01) and png_dpi(b"not a png") is None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(297 / 25.4 * 300), round(210 / 25.4 * 300))  # A4 portrait
    ink = np.argwhere(img[: img.shape[0] // 2] < 60)
    (y0, x0), (y1, x1) = ink.min(axis=0), ink.max(axis=0)
    assert (x1 - x0 + 1) / (300 / 25.4) == pytest.approx(120.0, abs=0.15)
    assert (y1 - y0 + 1) / (300 / 25.4) == pytest.approx(120.0, abs=0.15)
    paths = write_sheets(layout, tmp_path, "A4", 150, pdf=True)
    assert [p.name for p in paths][-1] == "tags.pdf" and all(p.is_file() for p in paths)


def test_bad_sheets_are_refused():
    with pytest.raises(ConfigError, match="page 'B5' is not one of"):
        compose_pages(TagLayout.grid(1, 1, 100.0, 80.0), "B5")
    with pytest.raises(ConfigError, match="no tags to print"):
        compose_pages(TagLayout([]))


def test_write_sheets_reports_progress(tmp_path):

    layout = TagLayout.grid(4, 2, 300.0, 120.0)  # 8 tags of 120 mm: 2 per A4 row, 2 pages at 72 dpi
    calls: list[tuple[int, int]] = []
    paths = write_sheets(layout, tmp_path, "A4", 72, True, progress=lambda d, t: calls.append((d, t)))
    pages = len(paths) - 1
    total = 8 + pages + 1
    assert pages >= 2 and {t for _, t in calls} == {total}  # the total is known from the start
    assert [d for d, _ in calls] == list(range(1, total + 1))
