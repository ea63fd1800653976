"""Session fixtures shared by every test folder."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
from hypothesis import settings

from rfmpose.testing.fixtures import make_tiny_world

# Property tests draw the same examples on every run, so that CI cannot go red on an example it
# drew by chance; HYPOTHESIS_PROFILE=explore searches new examples (run it when changing geometry).
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session", autouse=True)
def data_home(tmp_path_factory):
    """Point ``RFMPOSE_DATA`` at a session folder, so runs on the configs' default data roots
    (``debug=fast`` uses the tiny world) write there and share one generated world."""
    home = tmp_path_factory.mktemp("rfmpose_data")
    old = os.environ.get("RFMPOSE_DATA")
    os.environ["RFMPOSE_DATA"] = str(home)
    yield home
    if old is None:
        os.environ.pop("RFMPOSE_DATA", None)
    else:
        os.environ["RFMPOSE_DATA"] = old


@pytest.fixture(scope="session")
def tiny_world(data_home):
    """Root of the tiny synthetic world (train/test/seq splits), generated once per session
    where ``data=synth_tiny`` (and so ``debug=fast``) looks for it."""
    return make_tiny_world(data_home / "synth" / "tiny", seed=0)


@pytest.fixture(scope="session")
def tool():
    """``tool("noise_sweep")``: the script ``tools/noise_sweep.py`` imported as a module (once)."""
    root = Path(__file__).resolve().parents[1] / "tools"
    loaded = {}

    def load(name):
        if name not in loaded:
            spec = importlib.util.spec_from_file_location(f"rfmpose_tool_{name}", root / f"{name}.py")
            loaded[name] = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(loaded[name])
        return loaded[name]

    return load
