"""MkDocs hook: the tutorial notebook (``docs/tutorial.ipynb``) rendered into the Tutorial page,
its Markdown cells as they are and its code cells as Python blocks, so that the site shows the
notebook itself rather than a link to the raw file (no extra dependency: the notebook is JSON).
"""

from __future__ import annotations

import json
from pathlib import Path

PAGE = "tutorial.md"
NOTEBOOK = "tutorial.ipynb"
MARK = "<!-- notebook -->"
"""Where in the page the notebook goes (appended at the end when the page has no mark)."""


def render(notebook: Path) -> str:
    """The cells of ``notebook`` as Markdown."""
    cells = json.loads(notebook.read_text(encoding="utf-8"))["cells"]
    parts = []
    for cell in cells:
        source = "".join(cell.get("source", [])).strip("\n")
        if not source:
            continue
        if cell["cell_type"] == "code":
            parts.append(f"```python\n{source}\n```")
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
