"""`isac-ota config`: every scenario field with its default, allowed values and meaning."""
from __future__ import annotations


def add_arguments(p):
    p.add_argument("--toml", action="store_true", help="print the defaults as a TOML scenario file")


def run(args) -> int:
    from isac_ota.config import describe_fields

    rows = sorted(describe_fields(), key=lambda r: "." in r[0])  # top-level keys before tables
    if args.toml:
        section = None
        for name, default, rule, doc in rows:
            sec, _, key = name.rpartition(".")
            if sec != section:
                print(f"\n[{sec}]" if sec else "")
                section = sec
            print(f"# {doc} ({rule})" if rule else f"# {doc}")
            print(f"{key or name} = {_toml(default)}")
        return 0
    for name, default, rule, doc in rows:
        print(f"{name:<30} {str(default):<28} {rule:<28} {doc}")
    return 0


def _toml(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"
    return repr(v)
