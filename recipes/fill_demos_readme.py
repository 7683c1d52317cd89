"""Regenerate the table in demos/README.md from the shipped demo files: ``python recipes/fill_demos_readme.py``."""
from __future__ import annotations

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from builders import REPO_ROOT  # noqa: E402
from experts_table import table  # noqa: E402

START, END = "<!-- experts-table:start -->", "<!-- experts-table:end -->"


def main() -> None:
    path = REPO_ROOT / "demos" / "README.md"
    text = path.read_text()
    block = f"{START}\n{table()}\n{END}"
    if START in text:
        text = re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: block, text, flags=re.S)
    else:
        text = text.replace("EXPERTS_TABLE", block)
    path.write_text(text)
    print(block)


if __name__ == "__main__":
    main()
