"""The page's static pieces: the editor's style, the slider key guard, the legend, the colour
scale and the numbered grammar listing. Plain strings from trusted values only (labels are
identifiers, checked where they enter; text from the page is escaped with ``html.escape``)."""

from __future__ import annotations

import html
import re

import numpy as np

from ..overlay import heat
from ..palette import label_colors

# viser's GUI has no style hooks: one <style> element restyles the PSML editor (monospace, tall,
# no wrapping) and lets code blocks (grammar errors) wrap instead of clipping sideways. The key
# guard stops arrow/WASD key presses on a focused slider from also reaching viser's camera
# controls (a document listener that skips only form elements, not sliders). An inline handler
# is the one way to run a line of script from GUI HTML.
PAGE_HEAD = """<style>
textarea { font-family: ui-monospace, "DejaVu Sans Mono", Menlo, monospace !important;
           font-size: 12px !important; line-height: 1.35 !important; white-space: pre !important;
           overflow: auto !important; min-height: 32em !important; tab-size: 4; }
pre, pre code { white-space: pre-wrap !important; word-break: break-word; }
/* the editor's label above it, not beside: the whole width for the text (258 → 366 px) */
.mantine-Flex-root:has(> div > .mantine-Textarea-root) { flex-direction: column !important;
  align-items: stretch !important; gap: 2px !important; }
.mantine-Flex-root:has(> div > .mantine-Textarea-root) > * { width: 100% !important;
  max-width: none !important; flex: none !important; }
</style><img alt="" style="display:none" src="data:image/gif;base64,AA=="
onerror="if(!window.__wbKeys){window.__wbKeys=1;document.body.addEventListener('keydown',function(e){
if(e.target&&e.target.closest&&e.target.closest('[role=slider]'))e.stopPropagation();});}">"""

PANEL_QUOTE = 36  # screen cells of a source line an error quotes in the panel without wrapping (~46 fit)

SHARED_NOTE = ("<div style='font-size:0.8em;opacity:0.75'>Every browser tab on this server shows and edits "
               "<b>one shared state</b>: a change in one tab appears in all.</div>")  # fmt: skip


def legend(labels: tuple[str, ...]) -> str:
    swatches = "".join(
        f'<span style="display:inline-block;margin-right:10px"><span style="display:inline-block;'
        f"width:11px;height:11px;background:rgb({int(r * 255)},{int(g * 255)},{int(b * 255)});"
        f'border:1px solid #888;margin-right:4px"></span>{html.escape(lab)}</span>'
        for lab, (r, g, b) in label_colors(labels).items()
    )
    return f'<div style="font-size:0.85em;padding:2px 0">{swatches}</div>'


def colour_scale(vmax: float, unit: str) -> str:
    """A horizontal colour bar of :func:`~workbench.overlay.heat` from 0 to ``vmax``."""
    stops = heat(np.linspace(0, 1, 9)[None], vmax=1.0)[0]
    grad = ", ".join(f"rgb({r},{g},{b})" for r, g, b in stops)
    ticks = "".join(f"<span>{v:g}</span>" for v in np.linspace(0, vmax, 5))
    return (f'<div style="font-size:0.8em"><div style="height:10px;border:1px solid #888;'
            f'background:linear-gradient(to right, {grad})"></div>'
            f'<div style="display:flex;justify-content:space-between">{ticks}</div>'
            f'<div style="text-align:center;opacity:0.75">{html.escape(unit)}</div></div>')  # fmt: skip


_POS = re.compile(r":(\d+):(\d+):")


def error_position(message: str) -> tuple[int, int] | None:
    """(line, column) of the first ``FILE:LINE:COL:`` in a PSML error."""
    m = _POS.search(message)
    return (int(m.group(1)), int(m.group(2))) if m else None


def numbered_listing(source: str, mark: int | None = None) -> str:
    """The grammar with line numbers as HTML (``mark``: the line to highlight, an error's)."""
    rows = []
    for i, line in enumerate(source.splitlines() or [""], start=1):
        style = "background:rgba(230,60,60,0.25);white-space:pre-wrap;" if i == mark else ""  # all of it
        rows.append(f'<span style="{style}display:block"><span style="opacity:0.5;user-select:none">'
                    f"{i:4d} </span>{html.escape(line) or ' '}</span>")  # fmt: skip
    return ('<pre style="font-size:11px;line-height:1.3;max-height:30em;overflow:auto;white-space:pre !important;'
            'margin:0">' + "".join(rows) + "</pre>")  # fmt: skip


__all__ = ["PAGE_HEAD", "PANEL_QUOTE", "SHARED_NOTE", "colour_scale", "error_position", "legend", "numbered_listing"]
