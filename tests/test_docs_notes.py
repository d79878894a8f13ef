"""Every "NOTES n" the code and docs cite resolves to reading n in docs/model.md (NOTES.md itself is
not part of the repository)."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
CITE = re.compile(r"NOTES (\d+(?:\s*(?:-|,)\s*\d+)*)")


def _cited() -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    tops = [p for p in ROOT.iterdir() if not p.name.startswith(".") and p.name not in ("build", "dist")]
    files = [p for t in tops for p in ([t] if t.is_file() else t.rglob("*"))]
    for path in files:
        if path.suffix not in (".py", ".md", ".toml") or not path.is_file() or "egg-info" in str(path):
            continue
        for m in CITE.finditer(path.read_text(errors="replace")):
            for part in re.split(r"\s*,\s*", m.group(1)):
                lo, _, hi = part.partition("-")
                for n in range(int(lo), int(hi or lo) + 1):
                    out.setdefault(n, []).append(str(path.relative_to(ROOT)))
    return out


def _readings() -> dict[int, str]:
    text = (ROOT / "docs" / "model.md").read_text()
    sec = text.split("## Readings of the paper", 1)[1].split("\n## ", 1)[0]
    return {int(m.group(1)): m.group(2) for m in re.finditer(r"^(\d+)\. \*\*(.+?)\*\*", sec, re.M)}


def test_every_cited_reading_is_in_docs_model():
    cited, readings = _cited(), _readings()
    assert cited, "no NOTES citations found: the pattern is broken"
    missing = {n: files for n, files in cited.items() if n not in readings}
    assert not missing, f"NOTES cited without a reading in docs/model.md: {missing}"


def test_readings_are_numbered_once_and_in_order():
    readings = _readings()
    assert sorted(readings) == list(range(1, len(readings) + 1)) and len(readings) >= 16
