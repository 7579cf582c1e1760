"""A small structured report rendered twice: ``report.md`` and a self-contained ``report.html``.

The content is a list of blocks (headings, paragraphs, tables, figures). The Markdown version
links the PNG figures that sit beside it; the HTML version embeds them as base64 data URIs so it
can be mailed or archived as one file.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from report.format import fmt


class RunDirectory(Protocol):
    """Where a report and its figures go (e.g. :class:`render.outputs.RunWriter`, which moves
    the files into place when its block ends)."""

    def path(self, name: str) -> Path:
        """The path to write the file ``name`` to."""
        ...

    def write_text(self, name: str, text: str) -> Path:
        """Write ``text`` to the file ``name``."""
        ...


def _cell(value: Any) -> str:
    return fmt(value, 4) if isinstance(value, float) else str(value)


@dataclass
class Report:
    """Report content; add blocks in reading order, then call :meth:`markdown` / :meth:`html`."""

    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def heading(self, text: str) -> None:
        self.blocks.append(("heading", text))

    def paragraph(self, text: str) -> None:
        self.blocks.append(("paragraph", text))

    def table(self, columns: list[str], rows: list[list[Any]]) -> None:
        self.blocks.append(("table", (columns, rows)))

    def figure(self, path: Path, caption: str) -> None:
        """A PNG figure; ``path`` is where the file is now (it is read when rendering HTML)."""
        self.blocks.append(("figure", (Path(path), caption)))

    def markdown(self) -> str:
        """Markdown text; figures are linked by file name (they sit beside ``report.md``)."""
        lines = [f"# {self.title}", ""]
        for kind, body in self.blocks:
            if kind == "heading":
                lines += [f"## {body}", ""]
            elif kind == "paragraph":
                lines += [body, ""]
            elif kind == "table":
                columns, rows = body
                lines.append("| " + " | ".join(columns) + " |")
                lines.append("|" + "---|" * len(columns))
                lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
                lines.append("")
            else:
                path, caption = body
                lines += [f"![{caption}]({path.name})", "", f"*{caption}*", ""]
        return "\n".join(lines)

    def html(self) -> str:
        """Self-contained HTML: figures are embedded as base64 PNG data URIs."""
        esc = html.escape
        parts = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{esc(self.title)}</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
            "padding:4px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
            "figcaption{font-style:italic;margin-bottom:1.5em}</style></head><body>",
            f"<h1>{esc(self.title)}</h1>",
        ]
        for kind, body in self.blocks:
            if kind == "heading":
                parts.append(f"<h2>{esc(body)}</h2>")
            elif kind == "paragraph":
                parts.append(f"<p>{esc(body)}</p>")
            elif kind == "table":
                columns, rows = body
                head = "".join(f"<th>{esc(c)}</th>" for c in columns)
                body_rows = "".join(
                    "<tr>" + "".join(f"<td>{esc(_cell(v))}</td>" for v in row) + "</tr>"
                    for row in rows
                )
                parts.append(f"<table><tr>{head}</tr>{body_rows}</table>")
            else:
                path, caption = body
                data = base64.b64encode(path.read_bytes()).decode()
                parts.append(
                    f'<figure><img alt="{esc(caption)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{esc(caption)}</figcaption></figure>"
                )
        parts.append("</body></html>")
        return "\n".join(parts) + "\n"
