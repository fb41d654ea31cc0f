"""The shell commands of a Markdown page's code blocks, as the doc tests run them (README.md, docs/photos.md)."""

from __future__ import annotations

import re


def readme_commands(text: str) -> list[str]:
    """The shell commands of the page's ```bash blocks: continuations joined, comments dropped."""
    commands = []
    for block in re.findall(r"^```(?:bash|sh|console)\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
            if line:
                commands.append(line)
    return commands
