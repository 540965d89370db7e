"""A self-contained HTML report: tables, thumbnails embedded as base64 PNG, relative links. No external assets."""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from dlrecon.io.pictures import to_uint8

STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.2em .6em;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums}
.row{display:flex;flex-wrap:wrap;gap:6px;align-items:flex-start}
figure{margin:0}figcaption{font-size:.8em;color:#555}img{display:block}
.note{color:#666;font-size:.9em}
"""


def thumbnail(image: np.ndarray, width: int) -> np.ndarray:
    """Shrink an image [H, W(, 3)] to `width` pixels wide (never enlarged), aspect kept."""
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def png_data_uri(image: np.ndarray) -> str:
    """An RGB [H, W, 3] or grey [H, W] image as a `data:image/png;base64,...` URI."""
    image = to_uint8(image)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


class HtmlReport:
    """Builds one HTML page from headings, paragraphs, tables, image rows and links."""

    def __init__(self, title: str, thumb_width: int = 200):
        self.title = title
        self.thumb_width = thumb_width
        self.parts: list[str] = []

    def heading(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def paragraph(self, text: str, note: bool = False) -> None:
        cls = ' class="note"' if note else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        def cell(v: object) -> str:
            if isinstance(v, float):
                return f'<td class="n">{v:.4g}</td>' if abs(v) < 1e4 else f'<td class="n">{v:.0f}</td>'
            if isinstance(v, int):
                return f'<td class="n">{v}</td>'
            return f"<td>{html.escape('-' if v is None else str(v))}</td>"
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join("<tr>" + "".join(cell(v) for v in r) + "</tr>" for r in rows)
        self.parts.append(f"<table><tr>{head}</tr>{body}</table>")

    def images(self, items: Sequence[tuple[str, np.ndarray]], width: Optional[int] = None) -> None:
        """A row of (caption, image) thumbnails, embedded."""
        w = width or self.thumb_width
        figs = "".join(f'<figure><img src="{png_data_uri(thumbnail(img, w))}" alt="{html.escape(cap)}">'
                       f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, img in items)
        self.parts.append(f'<div class="row">{figs}</div>')

    def raw(self, markup: str) -> None:
        """A block of HTML as is (the caller escapes what needs escaping)."""
        self.parts.append(markup)

    def links(self, items: Sequence[tuple[str, str]]) -> None:
        """A list of (text, relative href) links."""
        lis = "".join(f'<li><a href="{html.escape(href)}">{html.escape(text)}</a></li>' for text, href in items)
        self.parts.append(f"<ul>{lis}</ul>")

    def html(self) -> str:
        return (f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(self.title)}</title>'
                f"<style>{STYLE}</style></head><body><h1>{html.escape(self.title)}</h1>"
                + "\n".join(self.parts) + "</body></html>\n")

    def write(self, path: Path) -> None:
        """Write the page (through a temporary file, so a reader never sees half a report)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(self.html(), encoding="utf-8")
        tmp.replace(path)
