"""The layering contract (pyproject.toml [tool.importlinter]): deploy -> roles and analysis -> the
shared package; no role imports another.  ``lint-imports`` shows the same on the command line."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint() -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
                           "sys.exit(lint_imports_command())"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_import_contract_kept():
    r = _lint()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "1 kept, 0 broken" in r.stdout


def test_import_contract_catches_a_sideways_import(tmp_path):
    """A role importing another role breaks the contract (checked on a copy of the tree)."""
    import shutil

    for d in ("isac_ota", "bs_controller", "uav_agent", "channel_emulator", "deploy"):
        shutil.copytree(ROOT / d, tmp_path / d, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    with open(tmp_path / "uav_agent" / "agent.py", "a") as fh:
        fh.write("\nimport bs_controller.core  # sideways\n")
    r = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, '.'); "
                        "from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "uav_agent is not allowed to import bs_controller" in r.stdout


def test_prose_names_the_channel_emulator_not_the_air():
    """One name (docs/architecture.md): prose, help texts and docstrings say 'the channel emulator'; ``air`` is
    its role id only (sender, keys, process lists, diagram arrows).  The paper's over-the-air physics keeps its
    name."""
    import re

    prose = re.compile(r"(?<!over )\b(?:the|an|a|restarted|new|silent)\s+air\b(?!-)|\bair's\b|\bair (?:latency|impairments|links?)\b",
                       re.I)
    files = [p for d in ("isac_ota", "deploy", "bs_controller", "uav_agent", "channel_emulator", "benchmarks")
             for p in (ROOT / d).rglob("*.py")]
    files += list((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in files
             for i, line in enumerate(p.read_text().splitlines(), 1) if prose.search(line)]
    assert not found, "\n".join(found[:20])


def test_blas_threads_are_pinned_in_one_place():
    """Constants once: the BLAS thread variables are set by ``isac_ota.constants.pin_blas_threads`` only (the CLI,
    the launcher's children, figures, benchmarks and tests call it), never written out beside it."""
    import re

    from isac_ota.constants import BLAS_THREAD_VARS

    own = re.compile(r"environ(?:\.setdefault\(|\[)\s*[\"'](?:%s)[\"']" % "|".join(BLAS_THREAD_VARS))
    files = [p for d in ("isac_ota", "deploy", "bs_controller", "uav_agent", "channel_emulator", "benchmarks", "tests")
             for p in (ROOT / d).rglob("*.py")]
    found = [f"{p.relative_to(ROOT)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
             if own.search(line)]
    assert not found, found


def test_importing_the_package_pins_blas_unless_the_user_chose():
    """``import isac_ota`` before numpy sets one BLAS thread (the CLI's bits from Python too); a user's value stays."""
    import os
    import subprocess
    import sys

    from isac_ota.constants import BLAS_THREAD_VARS

    code = "import os, isac_ota; print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('OMP_NUM_THREADS'))"
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARS}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]
    env.update({BLAS_THREAD_VARS[0]: "4"})   # the user's choice (OPENBLAS_NUM_THREADS)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["4", "1"]
