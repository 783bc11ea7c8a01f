"""CI runs what the README promises, and on CI a missing fixture is a failure, not a skip."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    return [b.strip() for b in blocks]


def test_ci_runs_exactly_the_readmes_test_command():
    install_and_test = _readme_commands()[1]
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert install_and_test in lines


def test_ci_exports_ci_true_before_the_tests_run():
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    test_line = next(i for i, ln in enumerate(lines) if "pytest" in ln and not ln.startswith("#"))
    exports = [i for i, ln in enumerate(lines) if re.fullmatch(r"export CI=true\b.*", ln)]
    assert exports and exports[0] < test_line, "a fresh clone would skip the fixture tests"


def _pytest_on(tmp_path: Path, source: str, ci: str | None) -> tuple[int, str]:
    """Run pytest on one test file with the project's conftest, CI set as given."""
    import os
    import shutil
    import subprocess
    import sys

    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_it.py").write_text(source)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    return run.returncode, run.stdout + run.stderr


def test_on_ci_a_missing_declared_dependency_fails_instead_of_skipping(tmp_path):
    source = (
        "import pytest\n"
        "def test_it():\n"
        "    pytest.importorskip('no_such_module_empathic', reason='not installed')\n"
    )
    code, out = _pytest_on(tmp_path, source, ci=None)
    assert code == 0 and "1 skipped" in out, out
    code, out = _pytest_on(tmp_path, source, ci="true")
    assert code == 1 and "1 failed" in out and "a declared dependency" in out, out
