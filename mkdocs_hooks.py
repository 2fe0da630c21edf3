"""MkDocs hook (mkdocs.yml `hooks:`): read lists and tables the way GitHub does.

Python-Markdown starts a list or a table only after a blank line; GitHub also starts one right after a
paragraph line. The READMEs this site includes (`--8<--`) are written for GitHub, so a preprocessor that runs
after the snippets (priority below their 32) puts a blank line before a top-level list item (an ordered one
only at 1, as in CommonMark) or table row that directly follows a paragraph line. Fenced code blocks are
left as they are.
"""

from __future__ import annotations

import re

from markdown import Extension
from markdown.preprocessors import Preprocessor

FENCE = re.compile(r"^\s*(`{3,}|~{3,})")
LIST_ITEM = re.compile(r"^([-*+]|\d+\.) ")


class BlankLineBeforeBlocks(Preprocessor):
    def run(self, lines: list[str]) -> list[str]:
        out, fence = [], None
        for line in lines:
            m = FENCE.match(line)
            if m and (fence is None or m.group(1)[0] == fence[0] and len(m.group(1)) >= len(fence)):
                fence = m.group(1) if fence is None else None
            elif fence is None and out and _starts_block(line, out[-1]):
                out.append("")
            out.append(line)
        return out


def _starts_block(line: str, prev: str) -> bool:
    if not prev.strip() or prev.startswith((" ", "\t", "#", "<", ">")):
        return False
    m = LIST_ITEM.match(line)
    if m:  # as in CommonMark, an ordered list interrupts a paragraph only when it starts at 1
        return not LIST_ITEM.match(prev) and m.group(1) in ("-", "*", "+", "1.")
    return line.startswith("|") and not prev.startswith("|")


class GithubBlocks(Extension):
    def extendMarkdown(self, md):  # noqa: N802 - Python-Markdown's name
        md.preprocessors.register(BlankLineBeforeBlocks(md), "github_blocks", 20)


def on_config(config):
    config.markdown_extensions.append(GithubBlocks())
    return config
