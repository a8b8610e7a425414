"""The studies' tests (benchmarks/tests, beside the studies they test; `make test` runs them after tests/).

benchmarks/ goes on sys.path, as it is for a script run as `python benchmarks/<script>.py`, so that the
tests import the study scripts and studylib by name; the library's test setup comes from tests/conftest.py
(the torch backend, a fixed seed per test, `requires_sim`).
"""

import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # `tests` (the library's tests package), as `python -m pytest` from ROOT has it
    sys.path.insert(0, str(ROOT))
if str(ROOT / "benchmarks") not in sys.path:  # last: a script's name never hides an installed module
    sys.path.append(str(ROOT / "benchmarks"))

from tests.conftest import _seed, requires_sim  # noqa: E402, F401  (_seed: autouse fixture, found by name)


@pytest.fixture(scope="session")
def smoke_reward_data(tmp_path_factory):
    """The reward study's --smoke demos, generated once for the session by the study's own code (studylib.make_set):
    its training split and the held-out sets (the test split, `validation`, `mt1`). The data depends on the
    reward study's data settings only, so every study test's reward OUT can start from a copy (`reward_out`)."""
    import study_rewards
    import studylib

    out = tmp_path_factory.mktemp("smoke-reward-data")
    args = studylib.parse_reward_args(["--smoke", "--out", str(out)])
    study_rewards.make_data(out, args)
    for name, settings in study_rewards.EXTRA_SETS.items():
        studylib.make_set(out, name, args, episodes=args.heldout_episodes, failures=args.heldout_failures, **settings)
    return out / "data"


@pytest.fixture
def reward_out(smoke_reward_data, tmp_path):
    """A fresh reward-study OUT (tmp_path/reward) holding a copy of the session's smoke demos (finished splits,
    `.complete` included, so the studies skip generating them) and nothing else: no settings, no runs."""
    out = tmp_path / "reward"
    shutil.copytree(smoke_reward_data, out / "data")
    return out
