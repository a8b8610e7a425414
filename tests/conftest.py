import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import open_liv

SHARED_DATA = Path(os.environ.get("OPEN_LIV_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"
EPIC_FRAMES = SHARED_DATA / "epic_open_microwave"

# "auto" would convert every test's fresh random model to OpenVINO (seconds each); the backends have
# their own tests (test_backends.py), which name the backend they check
os.environ["OPEN_LIV_BACKEND"] = "torch"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_rn():
    """A randomly initialised tiny-rn in fp32, eval mode (shared: tests must not modify it)."""
    torch.manual_seed(1234)
    return open_liv.create_model("tiny-rn", precision="fp32")


@pytest.fixture
def epic_frames():
    if not EPIC_FRAMES.is_dir():
        pytest.skip("../shared/data/epic_open_microwave is not present")
    return sorted(EPIC_FRAMES.glob("frame_*.jpg"))


def _has_sim() -> bool:
    """The [sim] extra (MetaWorld, MuJoCo, gymnasium) is installed; found without importing it, since
    MuJoCo must not be imported before a headless GL backend is chosen."""
    import importlib.util

    try:
        return all(importlib.util.find_spec(name) is not None for name in ("metaworld", "mujoco", "gymnasium"))
    except (ImportError, ValueError):  # ValueError: blocked in sys.modules (the no-sim tests do that)
        return False


requires_sim = pytest.mark.skipif(not _has_sim(), reason="needs the [sim] extra: pip install 'open-liv[sim]'")


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="session")
def browser():
    """Headless Chromium driven by Selenium (one for the session: starting one costs seconds), logging the
    page's console."""
    if CHROMIUM is None or CHROMEDRIVER is None:
        if os.environ.get("CI") == "true":
            pytest.fail("CI=true but Chromium/ChromeDriver are missing: scripts/setup_system.sh installs them")
        pytest.skip("no Chromium + ChromeDriver here (Debian: apt-get install chromium chromium-driver, or run "
                    "scripts/setup_system.sh as root)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1280,1000"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    yield driver
    driver.quit()


HOLD = """
import sys, time
from open_liv.jobs import lock_folder
lock_folder(sys.argv[1], sys.argv[2])
print("held", flush=True)
time.sleep(60)
"""


@pytest.fixture
def holder():
    """A live process that holds a folder the way a running command does; killed at the end."""
    procs = []

    def hold(folder: Path, command: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), command], stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "held"
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()
