"""One error type for every problem with PSML text, properties files and scenes."""

from __future__ import annotations

import unicodedata

QUOTE_CHARS = 160  # of a source line, quoted under an error


def quote(line: str, column: int, width: int) -> tuple[str, int]:
    """``line`` cut to at most ``width`` screen cells around 1-based ``column`` (``…`` marks a
    cut), and the caret's offset in cells (a wide character, CJK or emoji, takes two)."""
    cells = [2 if unicodedata.east_asian_width(c) in "WF" else 1 for c in line]
    at = min(column - 1, len(line))  # a column past the end: just after it
    if sum(cells) > width:  # the indentation goes first
        lead = min(len(line) - len(line.lstrip(" ")), at)
        line, cells, at = line[lead:], cells[lead:], at - lead
    if sum(cells) <= width:
        return line, sum(cells[:at])
    start, used = at, 0  # up to half the width before the caret, then on to the width
    while start > 0 and used + cells[start - 1] <= width // 2:
        start, used = start - 1, used + cells[start - 1]
    end = start
    used = 0
    while end < len(line) and used + cells[end] <= width:
        end, used = end + 1, used + cells[end]
    while start > 0 and used + cells[start - 1] <= width:  # the line's end came first: more before
        start, used = start - 1, used + cells[start - 1]
    cut = ("…" if start else "") + line[start:end] + ("…" if end < len(line) else "")
    return cut, (1 if start else 0) + sum(cells[start:at])


class PSMLError(Exception):
    """A problem at a place in a file: ``FILE:LINE:COL: message`` plus the line and a caret.

    ``line``/``column`` are 1-based and may be ``None`` when the problem has no position
    (a missing file, say).
    """

    def __init__(
        self,
        message: str,
        *,
        file: str = "<string>",
        line: int | None = None,
        column: int | None = None,
        source: str | None = None,
        hint: str | None = None,
    ) -> None:
        self.message = message
        self.file = file
        self.line = line
        self.column = column
        self.source = source
        self.hint = hint
        super().__init__(self.format())

    @property
    def where(self) -> str:
        if self.line is None:
            return self.file
        return f"{self.file}:{self.line}:{self.column or 1}"

    def format(self, width: int = QUOTE_CHARS) -> str:
        """The message; the source line quoted under it is cut to ``width`` screen cells around
        the caret when wider (a megabyte on one line; the page's narrow panel, where a wrapped
        line put the caret under another word), its indentation first."""
        text = f"{self.where}: {self.message}"
        if self.source is not None and self.line is not None:
            lines = self.source.splitlines()
            if 1 <= self.line <= len(lines):
                src, caret = quote(lines[self.line - 1].expandtabs(1), max(1, self.column or 1), width)
                text += f"\n    {src}\n    {' ' * caret}^"
        if self.hint:
            text += f"\n  hint: {self.hint}"
        return text


class PSMLWarning:
    """A non-fatal diagnostic (``check`` prints these)."""

    def __init__(self, message: str, file: str, line: int | None, column: int | None) -> None:
        self.message, self.file, self.line, self.column = message, file, line, column

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}:{self.column}"
        return f"{where}: warning: {self.message}"
