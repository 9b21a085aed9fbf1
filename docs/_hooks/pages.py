"""MkDocs hook: pages made from files that live outside docs/.

* ``notebooks/*.ipynb`` -> ``notebooks/<name>.md``: the stored notebooks (executed, with their
  outputs) rendered as Markdown, code cells as Python blocks, text outputs as text blocks and
  figures as PNG files beside the page.  Nothing is executed here: the test suite executes the
  notebooks, and ``python notebooks/_build.py`` regenerates them.
* ``benchmarks/RESULTS.md`` -> ``benchmarks.md``: the latest benchmark run and its history.
"""

from __future__ import annotations

import base64
import re
from pathlib import Path

import nbformat
from mkdocs.structure.files import File

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _text_block(text: str) -> str:
    text = _ANSI.sub("", text).rstrip("\n")
    return f"```text\n{text}\n```\n" if text.strip() else ""


def notebook_markdown(path: Path) -> tuple[str, list[tuple[str, bytes]]]:
    """(Markdown, [(image file name, PNG bytes)]) of one stored notebook."""
    book = nbformat.read(str(path), as_version=4)
    parts: list[str] = []
    images: list[tuple[str, bytes]] = []
    note = f"This page is the stored notebook `notebooks/{path.name}`, executed by the test suite."
    parts.append(f'!!! note "Notebook"\n    {note}\n')
    for k, cell in enumerate(book.cells):
        if cell.cell_type == "markdown":
            parts.append(cell.source.strip() + "\n")
            continue
        if cell.cell_type != "code":
            continue
        parts.append(f"```python\n{cell.source.strip()}\n```\n")
        for j, out in enumerate(cell.get("outputs", [])):
            kind = out.output_type
            if kind == "stream":
                parts.append(_text_block(out.text))
            elif kind in ("execute_result", "display_data"):
                data = out.get("data", {})
                if "image/png" in data:
                    name = f"{path.stem}_{k}_{j}.png"
                    images.append((name, base64.b64decode(data["image/png"])))
                    parts.append(f"![output of cell {k}]({name})\n")
                elif "text/plain" in data:
                    parts.append(_text_block(data["text/plain"]))
            elif kind == "error":
                parts.append(_text_block("\n".join(out.get("traceback", []))))
    return "\n".join(p for p in parts if p), images


def on_files(files, config):
    root = Path(config["config_file_path"]).parent
    for path in sorted((root / "notebooks").glob("*.ipynb")):
        md, images = notebook_markdown(path)
        files.append(File.generated(config, f"notebooks/{path.stem}.md", content=md))
        for name, data in images:
            files.append(File.generated(config, f"notebooks/{name}", content=data))
    results = (root / "benchmarks" / "RESULTS.md").read_text()
    files.append(File.generated(config, "benchmarks.md", content=results))
    return files
