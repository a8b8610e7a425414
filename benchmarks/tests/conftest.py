"""The studies' tests (benchmarks/tests, beside the studies they test; `make test` runs them after tests/).

benchmarks/ goes on sys.path, as it is for a script run as `python benchmarks/<script>.py`, so that the
tests import the study scripts and studylib by name; the library's test setup comes from tests/conftest.py
(the torch backend, a fixed seed per test, `requires_sim`).
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # `tests` (the library's tests package), as `python -m pytest` from ROOT has it
    sys.path.insert(0, str(ROOT))
if str(ROOT / "benchmarks") not in sys.path:  # last: a script's name never hides an installed module
    sys.path.append(str(ROOT / "benchmarks"))

from tests.conftest import _seed, requires_sim  # noqa: E402, F401  (_seed: autouse fixture, found by name)
