import os
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"

# `mwm` keeps compiled programs in $MWM_HOME/jax; tests that run the CLI (in process or as a
# subprocess) must not write there. tests/test_compilation.py turns it on where it checks it.
os.environ["MWM_COMPILE_CACHE"] = "0"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    return FIXTURES
