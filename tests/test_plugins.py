"""Plugins for real: the example package installed with pip, and a broken entry point."""

import os
import subprocess
import sys
import textwrap

import pytest

# pip-installs the example plugin and runs the CLI in subprocesses: the e2e tier.
pytestmark = pytest.mark.e2e

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "plugins", "rfmpose-example")


def rfmpose(*args, env=None, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "rfmpose", *args], capture_output=True, text=True, env=env, cwd=cwd
    )


@pytest.fixture(scope="module")
def example_installed():
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    done = subprocess.run(pip + ["install", "--no-deps", "--no-build-isolation", EXAMPLE], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    yield
    subprocess.run(pip + ["uninstall", "-y", "rfmpose-example"], capture_output=True, text=True)


def test_example_plugin_is_listed_with_its_distribution(example_installed):
    out = rfmpose("plugins")
    assert out.returncode == 0, out.stderr
    lines = [line for line in out.stdout.splitlines() if "mini_pointnet" in line or "trimmed_markley" in line]
    assert len(lines) == 2
    for line in lines:
        assert "rfmpose-example 0.1.0" in line
    check = rfmpose("plugins", "--check")
    assert check.returncode == 0, check.stdout + check.stderr
    assert "FAILED" not in check.stdout


def test_example_plugin_configs_compose_from_the_cli(example_installed):
    out = rfmpose("fit", "--cfg", "encoder=mini_pointnet", "aggregator=trimmed_markley")
    assert out.returncode == 0, out.stderr
    assert "name: mini_pointnet" in out.stdout and "trim: 0.2" in out.stdout


def test_example_plugin_in_a_short_fit(example_installed, tmp_path):
    out = rfmpose("fit", "stage=fm", "debug=fast", "encoder=mini_pointnet", "aggregator=trimmed_markley", f"output_root={tmp_path}")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    ckpts = [os.path.join(d, f) for d, _, fs in os.walk(tmp_path) for f in fs if f.endswith(".ckpt")]
    assert ckpts, "the fit wrote no checkpoint"


def test_example_plugin_adds_a_training_recipe(example_installed, tmp_path):
    """A recipe from an entry point is a stage of `rfmpose fit`, and its checkpoint runs in eval."""
    run = tmp_path / "fit"
    out = rfmpose("fit", "stage=fm_head", "debug=fast", f"run_dir={run}")
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    ckpt = run / "checkpoints" / "last.ckpt"
    import torch

    assert torch.load(ckpt, weights_only=True)["rfmpose"]["stage"] == "fm_head"
    done = rfmpose("eval", f"ckpt={ckpt}", "debug=fast", f"run_dir={tmp_path / 'eval'}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "eval" / "metrics.json").is_file()


def test_example_plugin_own_tests_pass(example_installed):
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", os.path.join(EXAMPLE, "tests")],
        capture_output=True,
        text=True,
        cwd=EXAMPLE,
    )
    assert out.returncode == 0, out.stdout[-3000:]


def _broken_plugin(tmp_path):
    """A distribution (metadata only, on PYTHONPATH) whose encoder module raises at import."""
    site = tmp_path / "site"
    info = site / "broken_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[rfmpose.encoders]\nbroken = broken_plugin_mod:Encoder\n"
        "[rfmpose.aggregators]\nalso_fine = rfmpose.inference.aggregators:MeanAggregator\n"
    )
    (site / "broken_plugin_mod.py").write_text(textwrap.dedent("""
        raise RuntimeError("this plugin is broken on purpose")
    """))
    env = dict(os.environ, PYTHONPATH=str(site) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return env


def test_broken_plugin_breaks_only_its_own_name(tmp_path):
    env = _broken_plugin(tmp_path)
    assert rfmpose("--help", env=env).returncode == 0
    listing = rfmpose("plugins", env=env)
    assert listing.returncode == 0, listing.stderr
    assert "broken" in listing.stdout and "broken-plugin 0.1" in listing.stdout
    check = rfmpose("plugins", "--check", env=env)
    assert check.returncode == 1
    failed = [line for line in check.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and "broken on purpose" in failed[0]
    # Using the broken name is a one-line error; every other component still works.
    code = (
        "from rfmpose import registry as r\n"
        "assert r.build('aggregator', 'also_fine') is not None\n"
        "assert r.build('encoder', 'pointnet') is not None\n"
        "try:\n    r.build('encoder', 'broken')\nexcept r.RegistryError as e:\n    print('ERR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert "ERR encoder plugin 'broken' from broken-plugin 0.1 failed to import" in out.stdout


def _hostile_plugin(tmp_path):
    """A distribution whose estimator modules raise or call sys.exit at import, and whose config
    package raises at import, next to one working estimator."""
    site = tmp_path / "site"
    info = site / "hostile_plugin-0.2.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hostile-plugin\nVersion: 0.2\n")
    (info / "entry_points.txt").write_text(
        "[rfmpose.estimators]\nraises = hostile_raises:Estimator\nexits = hostile_exits:Estimator\n"
        "fine = rfmpose.inference.estimators:CentroidEstimator\n"
        "[rfmpose.configs]\nhostile = hostile_configs\n"
    )
    (site / "hostile_raises.py").write_text('raise RuntimeError("estimator broken on purpose\\nsecond line")\n')
    (site / "hostile_exits.py").write_text("import sys\nsys.exit(3)\n")
    (site / "hostile_configs").mkdir()
    (site / "hostile_configs" / "__init__.py").write_text('raise ImportError("config package broken on purpose")\n')
    return dict(os.environ, PYTHONPATH=str(site) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_plugin_raising_or_exiting_at_import_breaks_only_its_own_name(tmp_path):
    env = _hostile_plugin(tmp_path)
    code = textwrap.dedent(f"""
        from rfmpose import registry
        from rfmpose.cli import main
        for args in (["eval", "ckpt=baseline:raises"], ["eval", "ckpt=baseline:exits"],
                     ["fit", "--cfg", "encoder=pointnet2"], ["plugins", "--kind", "estimator"]):
            extra = ["output_root={tmp_path / 'out'}"] if args[0] == "eval" else []
            print("EXIT", args[-1], main(args + extra), flush=True)
        print("EXIT fine", type(registry.build("estimator", "fine")).__name__)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=str(tmp_path))
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    exits = dict(line.split()[1:] for line in out.stdout.splitlines() if line.startswith("EXIT"))
    assert exits == {"ckpt=baseline:raises": "2", "ckpt=baseline:exits": "2", "encoder=pointnet2": "0",
                     "estimator": "0", "fine": "CentroidEstimator"}, out.stdout[-2000:] + out.stderr[-2000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("rfmpose eval: error:")]
    assert errors == [
        "rfmpose eval: error: ckpt=baseline:raises: estimator plugin 'raises' from hostile-plugin 0.2 failed to "
        "import (hostile_raises:Estimator): RuntimeError: estimator broken on purpose",
        "rfmpose eval: error: ckpt=baseline:exits: estimator plugin 'exits' from hostile-plugin 0.2 failed to "
        "import (hostile_exits:Estimator): SystemExit: 3",
    ]
    warnings = {line for line in out.stderr.splitlines() if line.startswith("rfmpose: warning:")}
    assert warnings == {"rfmpose: warning: config package 'hostile_configs' of hostile-plugin 0.2 failed to import "
                        "(ImportError: config package broken on purpose); its configs are skipped"}
    listed = [line.split()[1] for line in out.stdout.splitlines() if line.startswith("estimator ")]
    assert {"centroid", "raises", "exits", "fine"} <= set(listed)
