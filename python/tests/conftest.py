"""Shared fixtures: the `macacc` command line the Python results are
checked against (the CLI is an independent path through the same Rust
library: its own argument handling, its own loops, its own CSV)."""

import csv
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def macacc_bin() -> Path:
    """target/release/macacc, built (or brought up to date) first; the
    MACACC_BIN environment variable names another binary instead."""
    if os.environ.get("MACACC_BIN"):
        return Path(os.environ["MACACC_BIN"])
    if shutil.which("cargo") is None:
        msg = "cargo is missing: cannot build target/release/macacc"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    subprocess.run(
        ["cargo", "build", "--release", "--locked", "--bin", "macacc"],
        cwd=ROOT,
        check=True,
    )
    return ROOT / "target" / "release" / "macacc"


def run_cli(binary: Path, *args: str) -> None:
    """Run the CLI; a failure shows its stderr."""
    r = subprocess.run([str(binary), *args], capture_output=True, text=True)
    assert r.returncode == 0, f"macacc {' '.join(args)} failed: {r.stderr}"


def read_csv(path: Path) -> list:
    """Rows of a `macacc simulate` CSV as dicts of strings."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
