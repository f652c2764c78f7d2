"""The README's module table lists the files of mononerd/models."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_module_table_matches_the_model_files():
    text = (ROOT / "README.md").read_text()
    start = text.index("One module per section of the paper (`mononerd/models/`)")
    table = text[start:text.index("\n\n", text.index("| module |", start))]
    listed = set(re.findall(r"`(\w+\.py)`", "\n".join(
        line.split("|")[1] for line in table.splitlines() if line.startswith("| `"))))
    files = {p.name for p in (ROOT / "mononerd" / "models").glob("*.py")} - {"__init__.py"}
    assert listed == files
