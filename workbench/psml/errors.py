"""One error type for every problem with PSML text, properties files and scenes."""

from __future__ import annotations

QUOTE_CHARS = 160  # of a source line, quoted under an error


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
        """The message; the source line quoted under it is cut to ``width`` characters around the
        caret when longer (a megabyte on one line; the page's narrow panel, where a wrapped line
        put the caret under another word), its indentation first."""
        text = f"{self.where}: {self.message}"
        if self.source is not None and self.line is not None:
            lines = self.source.splitlines()
            if 1 <= self.line <= len(lines):
                src = lines[self.line - 1].expandtabs(1)
                col = max(1, self.column or 1)
                if len(src) > width:
                    lead = min(len(src) - len(src.lstrip(" ")), col - 1)
                    src, col = src[lead:], col - lead
                if len(src) > width:
                    start = min(max(0, col - 1 - width // 2), len(src) - width)
                    more = start + width < len(src)
                    src = ("…" if start else "") + src[start : start + width] + ("…" if more else "")
                    col -= start - (1 if start else 0)
                text += f"\n    {src}\n    {' ' * (col - 1)}^"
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
