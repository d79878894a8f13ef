"""Regenerate the generated parts of docs/protocol.md (the key-space table ``keys.key_table()``, from
``keys.KEY_SPACE``, and the schema as ``.proto``, ``schema.proto_source()``) and of docs/architecture.md
(what each process publishes and subscribes to, ``keys.role_table()``, from the same table) and of
docs/security.md (what the router lets each process put, ``keys.put_table()``).

    python -m isac_ota.protocol.docgen            # rewrite docs/protocol.md in place
    python -m isac_ota.protocol.docgen --check    # exit 1 if it is stale (tests/test_protocol.py checks too)

Each generated block sits between ``<!-- generated: NAME -->`` and ``<!-- end generated: NAME -->``."""
from __future__ import annotations

import re
import sys
from pathlib import Path

from . import keys
from .schema import proto_source

DOCS = Path(__file__).resolve().parents[2] / "docs"
DOC = DOCS / "protocol.md"


def blocks() -> dict[str, dict[str, str]]:
    """The generated blocks of each document: {file name: {block name: body}}."""
    return {"protocol.md": {"key-table": keys.key_table(), "proto": "```proto\n" + proto_source().strip() + "\n```"},
            "architecture.md": {"role-keys": keys.role_table()},
            "security.md": {"may-put": keys.put_table()}}


def render(text: str, doc: str = "protocol.md") -> str:
    for name, body in blocks()[doc].items():
        pat = re.compile(rf"(<!-- generated: {name} -->\n).*?(\n<!-- end generated: {name} -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"docs/{doc} has no generated block {name!r}")
        text = pat.sub(lambda m: m.group(1) + body + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    stale = 0
    for doc in blocks():
        path = DOCS / doc
        old = path.read_text()
        new = render(old, doc)
        if new == old:
            continue
        if "--check" in argv:
            print(f"docs/{doc} is stale: python -m isac_ota.protocol.docgen", file=sys.stderr)
            stale = 1
        else:
            path.write_text(new)
    return stale


if __name__ == "__main__":
    sys.exit(main())
