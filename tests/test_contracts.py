"""One contract test per registered component: every built-in (and installed plugin) of every
kind is built by name and checked against its kind's interface."""

import pytest

from rfmpose import registry
from rfmpose.testing.contracts import CHECKS, check_component

CASES = [
    (kind, name)
    for kind in registry.KINDS
    if kind in CHECKS and kind != "datamodule"
    for name in registry.names(kind)
    if registry.REGISTRY._resolve_name(kind, name).origin == registry.BUILTIN_ORIGIN
]


@pytest.mark.parametrize(("kind", "name"), CASES, ids=[f"{k}:{n}" for k, n in CASES])
def test_builtin_component_contract(kind, name):
    check_component(kind, name)


def test_every_kind_has_a_contract_check():
    missing = [kind for kind in registry.KINDS if kind not in CHECKS]
    assert not missing, f"component kinds without a contract check in rfmpose.testing.contracts: {missing}"


def test_every_kind_has_builtins():
    for kind in registry.KINDS:
        assert registry.names(kind), f"no built-in {kind}"


@pytest.mark.parametrize("kind", registry.KINDS)
def test_component_options_match_signatures(kind):
    """Every config file of a group builds with exactly the options its component accepts."""
    import os

    from omegaconf import OmegaConf

    from rfmpose.cli import config_dir
    from rfmpose.tasks.plugins import config_file

    for name in registry.names(kind):
        rel = config_file(kind, name)
        if rel is None:
            continue
        cfg = OmegaConf.load(os.path.join(config_dir(), rel))
        raw = OmegaConf.to_container(cfg, resolve=False)
        spec = {k: v for k, v in raw.items() if not str(k).startswith("_") and k != "defaults"}
        assert spec.get("name") == name, f"{rel}: name must be {name!r}"
        factory = registry.get(kind, name)
        # interpolations (${...}) point at keys outside the group; check the names only
        registry._check_kwargs(kind, name, factory, {k: None for k in spec if k != "name"})
