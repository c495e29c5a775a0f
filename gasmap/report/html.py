"""A small builder for self-contained HTML pages: every image is embedded as a base64 data URI,
the stylesheet is inline, nothing is fetched from anywhere."""

from __future__ import annotations

import base64
import html as _html
from pathlib import Path

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1200px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #1f77b4;padding-bottom:.2em}
h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}
h3{font-size:1.05em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
th,td{border:1px solid #ddd;padding:.3em .6em;text-align:left;vertical-align:top}
th{background:#f3f6fa}
td small code{color:#777}
.na{color:#a33;font-style:italic}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.5em .8em;margin:.8em 0}
figure{margin:.8em 0}
figcaption{font-size:.88em;color:#555}
img{max-width:100%;height:auto;border:1px solid #eee}
"""


def esc(text) -> str:
    return _html.escape(str(text), quote=True)


def na(reason: str) -> str:
    """An "n/a" cell with its reason shown (and as a tooltip)."""
    return f'<span class="na" title="{esc(reason)}">n/a — {esc(reason)}</span>'


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


class Page:
    """Append-only HTML document."""

    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = []

    def h1(self, text: str) -> None:
        self.parts.append(f"<h1>{esc(text)}</h1>")

    def h2(self, text: str) -> None:
        self.parts.append(f"<h2>{esc(text)}</h2>")

    def h3(self, text: str) -> None:
        self.parts.append(f"<h3>{esc(text)}</h3>")

    def p(self, text: str, raw: bool = False) -> None:
        self.parts.append(f"<p>{text if raw else esc(text)}</p>")

    def note(self, text: str) -> None:
        self.parts.append(f'<div class="note">{esc(text)}</div>')

    def table(self, header: list[str], rows: list[list], raw: bool = False) -> None:
        """``raw``: cells are already HTML (the caller escaped them)."""
        cell = (lambda v: str(v)) if raw else esc
        out = ["<table><thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr></thead><tbody>"]
        for r in rows:
            out.append("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>")
        out.append("</tbody></table>")
        self.parts.append("".join(out))

    def kv(self, data: dict) -> None:
        self.table(["key", "value"], [[k, _short(v)] for k, v in data.items()])

    def figure(self, png: bytes | None, caption: str, reason: str | None = None) -> None:
        if png is None:
            self.parts.append(f"<p>{na(reason or 'figure not available')}</p>")
            return
        self.parts.append(f'<figure><img alt="{esc(caption)}" src="{data_uri(png, "image/png")}">'
                          f"<figcaption>{esc(caption)}</figcaption></figure>")

    def image_file(self, path: Path, caption: str, reason: str = "", max_width: int | None = None) -> None:
        """Embed an image file (re-encoded as JPEG when ``max_width`` is given, to keep the page small)."""
        path = Path(path)
        if not path.is_file():
            self.parts.append(f"<p>{na(reason or f'{path.name} not found')}</p>")
            return
        data, mime = path.read_bytes(), "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
        if max_width is not None:
            import cv2
            import numpy as np
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                self.parts.append(f"<p>{na(f'{path.name} is not a readable image')}</p>")
                return
            if img.shape[1] > max_width:
                h = int(round(img.shape[0] * max_width / img.shape[1]))
                img = cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
            data, mime = buf.tobytes(), "image/jpeg"
        self.parts.append(f'<figure style="display:inline-block;margin-right:.6em"><img alt="{esc(caption)}" '
                          f'src="{data_uri(data, mime)}"><figcaption>{esc(caption)}</figcaption></figure>')

    def render(self) -> str:
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{esc(self.title)}</title><style>{CSS}</style></head><body>\n"
                + "\n".join(self.parts) + "\n</body></html>\n")


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, dict)):
        s = str(v)
        return s if len(s) < 120 else s[:117] + "..."
    return str(v)
