"""Regenerate the generated parts of docs/protocol.md: the key-space table (``keys.key_table()``, from
``keys.KEY_SPACE``) and the schema as ``.proto`` (``schema.proto_source()``).

    python -m isac_ota.protocol.docgen            # rewrite docs/protocol.md in place
    python -m isac_ota.protocol.docgen --check    # exit 1 if it is stale (tests/test_protocol.py checks too)

Each generated block sits between ``<!-- generated: NAME -->`` and ``<!-- end generated: NAME -->``."""
from __future__ import annotations

import re
import sys
from pathlib import Path

from . import keys
from .schema import proto_source

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def blocks() -> dict[str, str]:
    return {"key-table": keys.key_table(), "proto": "```proto\n" + proto_source().strip() + "\n```"}


def render(text: str) -> str:
    for name, body in blocks().items():
        pat = re.compile(rf"(<!-- generated: {name} -->\n).*?(\n<!-- end generated: {name} -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"docs/protocol.md has no generated block {name!r}")
        text = pat.sub(lambda m: m.group(1) + body + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    old = DOC.read_text()
    new = render(old)
    if "--check" in argv:
        if new != old:
            print("docs/protocol.md is stale: python -m isac_ota.protocol.docgen", file=sys.stderr)
            return 1
        return 0
    if new != old:
        DOC.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
