"""MkDocs hook: the tutorial notebook (``docs/tutorial.ipynb``) rendered into the Tutorial page:
its Markdown cells as they are, its code cells as Python blocks followed by their saved outputs
(figures, tables, text; the notebook is shipped without outputs, so that those a reader sees
are of their own run), so that the site shows the notebook itself rather than a link to the raw
file (no extra dependency: the notebook is JSON)."""

from __future__ import annotations

import json
from pathlib import Path

PAGE = "tutorial.md"
NOTEBOOK = "tutorial.ipynb"
MARK = "<!-- notebook -->"
"""Where in the page the notebook goes (appended at the end when the page has no mark)."""


def _text(value: str | list[str]) -> str:
    return "".join(value) if isinstance(value, list) else value


def _output(out: dict) -> str | None:
    """One saved output of a code cell as Markdown: a figure as an image, a table as its
    HTML, text as a text block (``None`` for what a page cannot show)."""
    if out.get("output_type") == "stream":
        text = _text(out.get("text", "")).strip("\n")
        return f"```text\n{text}\n```" if text else None
    data = out.get("data", {})
    if "image/png" in data:
        return f'<img alt="figure" src="data:image/png;base64,{_text(data["image/png"]).strip()}">'
    if "text/html" in data:
        return _text(data["text/html"]).strip()
    if "text/plain" in data:
        return f"```text\n{_text(data['text/plain']).strip()}\n```"
    return None


def render(notebook: Path) -> str:
    """The cells of ``notebook`` as Markdown, each code cell followed by its saved outputs."""
    cells = json.loads(notebook.read_text(encoding="utf-8"))["cells"]
    parts = []
    for cell in cells:
        source = _text(cell.get("source", [])).strip("\n")
        if not source:
            continue
        if cell["cell_type"] == "code":
            parts.append(f"```python\n{source}\n```")
            parts.extend(filter(None, (_output(o) for o in cell.get("outputs", []))))
        elif cell["cell_type"] == "markdown":
            parts.append(source)
    return "\n\n".join(parts) + "\n"


def on_page_markdown(markdown: str, page, config, files, **kwargs) -> str:
    """The Tutorial page with the notebook's cells at its mark."""
    if page.file.src_uri != PAGE:
        return markdown
    cells = render(Path(config["docs_dir"]) / NOTEBOOK)
    if MARK in markdown:
        return markdown.replace(MARK, cells)
    return f"{markdown.rstrip()}\n\n{cells}"
