"""Shared test helpers: where the original study's fixtures live, and how to ask for them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# The fixtures are not ours to ship: they sit beside the checkout (../shared/fixtures),
# or wherever EMPATHIC_FIXTURES points.
FIXTURES = Path(
    os.environ.get("EMPATHIC_FIXTURES")
    or Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"
)


ON_CI = os.environ.get("CI", "").lower() == "true"

if ON_CI:
    # CI installs every dependency pyproject.toml declares (the package and its test extra):
    # an import that fails there is a broken install, never a reason to skip quietly.
    _importorskip = pytest.importorskip

    def _import_or_fail(modname: str, minversion: str | None = None, reason: str | None = None):
        try:
            return _importorskip(modname, minversion=minversion, reason=reason)
        except pytest.skip.Exception as e:
            pytest.fail(f"CI=true: {modname} cannot be imported ({e}); it is a declared dependency")

    pytest.importorskip = _import_or_fail


def fixture_path(*parts: str) -> Path:
    """The path of a shared fixture; skip (or, on CI, fail) when it is not there."""
    path = FIXTURES.joinpath(*parts)
    if not path.exists():
        reason = (
            f"fixture {'/'.join(parts)} not found under {FIXTURES}: the original study's"
            " recordings live beside the checkout in ../shared/fixtures (or set EMPATHIC_FIXTURES)"
        )
        if ON_CI:
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@pytest.fixture
def shared():
    """``shared("openface", "nod.csv")`` -> the fixture's path (skips or fails when absent)."""
    return fixture_path


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A small simulated stage-1 dataset: 4 participants x 3 episodes from a pool of 3."""
    from app.bridges.stage1 import SimulationConfig, simulate_dataset

    root = tmp_path_factory.mktemp("tiny") / "dataset"
    simulate_dataset(root, SimulationConfig(participants=4, episodes=3, pool=3, seed=99))
    return root


@pytest.fixture
def cli(capsys):
    """Run the empathic command line as a user would: ``cli("dataset", "check", path)`` ->
    (exit code, stdout, stderr). Whatever happens, no traceback may reach the user."""
    from app.cli import main

    def run(*args):
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:  # argparse's usage errors and --help exit this way
            code = e.code if isinstance(e.code, int) else 2
        out = capsys.readouterr()
        assert "Traceback" not in out.out + out.err
        return code, out.out, out.err

    return run
