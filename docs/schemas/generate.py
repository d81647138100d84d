"""Write the JSON schema of every wire payload into this directory (docs/wire.md).

Run from the repository root after changing a payload model::

    .venv/bin/python docs/schemas/generate.py

``tests/common/test_wire_schemas.py`` fails while a file here differs from what
this script writes (``common.wire_schemas.json_schemas``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def render(schema: dict) -> str:
    """The text of one schema file: sorted keys, two-space indent, final newline."""
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main() -> int:
    sys.path.insert(0, str(HERE.parents[1]))
    from common.wire_schemas import json_schemas

    schemas = json_schemas()
    for old in HERE.glob("*.json"):
        if old.stem not in schemas:
            old.unlink()
    for name, schema in schemas.items():
        (HERE / f"{name}.json").write_text(render(schema), encoding="utf-8")
    print(f"wrote {len(schemas)} schemas to {HERE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
