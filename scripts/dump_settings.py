"""Write the settings table of docs/operations.md from app/settings/ (tests fail when the two
differ): the lines between its markers are replaced.

python scripts/dump_settings.py
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.settings import settings_table  # noqa: E402

BEGIN = "<!-- the settings: made by scripts/dump_settings.py from app/settings/ -->\n"
END = "<!-- end of the settings -->\n"

if __name__ == "__main__":
    doc = ROOT / "docs" / "operations.md"
    text = doc.read_text()
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    doc.write_text(head + BEGIN + settings_table() + END + tail)
    print(f"wrote the settings table of {doc}")
