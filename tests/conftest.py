from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = REPO.parent / "shared" / "real"


@pytest.fixture(scope="session")
def real_files():
    files = sorted(REAL_DIR.glob("*.csv"))
    if not files:
        pytest.skip(f"real recordings not found in {REAL_DIR}")
    return files


@pytest.fixture(scope="session")
def validation_file(real_files):
    return next(f for f in real_files if f.name.startswith("inertia13"))
