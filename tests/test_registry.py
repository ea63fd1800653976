"""The registry: lookups, aliases, duplicates, lazy built-ins and entry-point plugins."""

import subprocess
import sys
from types import SimpleNamespace

import pytest

from rfmpose import registry
from rfmpose.registry import RegistryError


class FakeEntryPoint:
    def __init__(self, name, value, dist="acme-pose", version="1.2.3", load=None):
        self.name, self.value = name, value
        self.dist = SimpleNamespace(name=dist, version=version)
        self._load = load
        self.loaded = 0

    def load(self):
        self.loaded += 1
        if isinstance(self._load, Exception):
            raise self._load
        return self._load


@pytest.fixture
def reg(monkeypatch):
    """The process registry with built-ins loaded, entry points replaced by whatever the test
    puts in ``reg.eps``, and its state restored afterwards."""
    r = registry.REGISTRY
    for kind in ("aggregator", "ranker", "pose", "integrator"):
        r.names(kind)  # load the built-ins of the kinds these tests use
    saved = (
        {k: dict(v) for k, v in r._entries.items()},
        {k: dict(v) for k, v in r._aliases.items()},
        set(r._plugins_discovered),
    )
    eps: dict[str, list] = {}
    monkeypatch.setattr(registry, "_entry_points", lambda group: eps.get(group, []))
    r._entries = {k: {n: e for n, e in v.items() if e.origin == registry.BUILTIN_ORIGIN} for k, v in r._entries.items()}
    r._plugins_discovered = set()
    r.eps = eps
    yield r
    r._entries, r._aliases, r._plugins_discovered = saved
    del r.eps


def test_register_get_build_and_alias(reg):
    @reg.register("aggregator", "halfway", aliases=("hw",))
    class Halfway:
        def __init__(self, weight: float = 0.5):
            self.weight = weight

    assert reg.get("aggregator", "hw") is Halfway
    built = reg.build("aggregator", {"name": "halfway", "weight": 0.25})
    assert built.weight == 0.25
    assert reg.build("aggregator", "hw", weight=0.1).weight == 0.1
    assert "halfway" in reg.names("aggregator") and "markley" in reg.names("aggregator")


def test_miss_names_kind_name_and_available(reg):
    with pytest.raises(RegistryError) as err:
        reg.get("aggregator", "markly")
    msg = str(err.value)
    assert "aggregator" in msg and "'markly'" in msg
    for name in ("markley", "mean", "best"):
        assert name in msg


def test_unknown_kind(reg):
    with pytest.raises(RegistryError, match="unknown component kind 'encodr'"):
        reg.get("encodr", "x")


def test_unknown_option_names_it_and_the_accepted_ones(reg):
    with pytest.raises(TypeError, match=r"unknown option\(s\) sead.*accepts: seed"):
        reg.build("ranker", {"name": "random", "sead": 1})


def test_builtin_names_are_reserved(reg):
    with pytest.raises(RegistryError) as err:

        @reg.register("aggregator", "markley")
        class Mine:
            pass

    msg = str(err.value)
    assert "built-in" in msg and "MarkleyAggregator" in msg and "Mine" in msg and "reserved" in msg


def test_alias_clash_is_a_duplicate(reg):
    with pytest.raises(RegistryError, match="duplicate aggregator name 'chordal_mean'"):
        reg.register("aggregator", "other", aliases=("chordal_mean",))(type("Other", (), {}))


def test_duplicate_between_two_modules_names_both(reg):
    reg.register("ranker", "mine", origin="pkg-a 1.0")(type("A", (), {}))
    with pytest.raises(RegistryError) as err:
        reg.register("ranker", "mine", origin="pkg-b 2.0")(type("B", (), {}))
    assert "pkg-a 1.0" in str(err.value) and "pkg-b 2.0" in str(err.value)


def test_builtins_load_lazily_per_kind():
    code = (
        "import sys; from rfmpose import registry; "
        "assert 'rfmpose.inference.aggregators' not in sys.modules; "
        "registry.names('aggregator'); "
        "assert 'rfmpose.inference.aggregators' in sys.modules; "
        "assert 'rfmpose.inference.rankers' not in sys.modules; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


def test_plugin_discovered_from_metadata_and_imported_only_when_built(reg):
    class Trimmed:
        def __init__(self, trim: float = 0.1):
            self.trim = trim

    ep = FakeEntryPoint("trimmed", "acme.agg:Trimmed", load=Trimmed)
    reg.eps["rfmpose.aggregators"] = [ep]
    assert "trimmed" in reg.names("aggregator")
    assert ep.loaded == 0, "discovery must not import the plugin"
    entry = next(e for e in reg.entries("aggregator") if e.name == "trimmed")
    assert entry.origin == "acme-pose 1.2.3" and entry.qualname == "acme.agg:Trimmed"
    assert reg.build("aggregator", {"name": "trimmed", "trim": 0.2}).trim == 0.2
    assert ep.loaded == 1


def test_broken_plugin_breaks_only_its_name(reg):
    bad = FakeEntryPoint("broken", "acme.bad:Enc", load=ImportError("No module named 'acme.bad'"))
    good = FakeEntryPoint("fine", "acme.good:Enc", load=type("Enc", (), {}))
    reg.eps["rfmpose.aggregators"] = [bad, good]
    assert {"broken", "fine"} <= set(reg.names("aggregator"))
    assert reg.get("aggregator", "fine") is not None
    with pytest.raises(RegistryError) as err:
        reg.get("aggregator", "broken")
    assert "acme-pose 1.2.3" in str(err.value) and "acme.bad" in str(err.value)
    assert reg.get("aggregator", "markley") is not None  # built-ins unaffected
    checked = {e.name: error for e, error in reg.check("aggregator")}
    assert checked["fine"] is None and "failed to import" in checked["broken"]


def test_plugin_cannot_take_a_builtin_name(reg):
    ep = FakeEntryPoint("markley", "acme.agg:Markley", load=type("M", (), {}))
    reg.eps["rfmpose.aggregators"] = [ep]
    from rfmpose.inference.aggregators import MarkleyAggregator

    assert reg.get("aggregator", "markley") is MarkleyAggregator
    errors = [error for e, error in reg.check("aggregator") if error]
    assert errors and "reserved" in errors[0] and "acme-pose 1.2.3" in errors[0]


def test_two_plugins_with_one_name(reg):
    a = FakeEntryPoint("same", "a.m:X", dist="dist-a", load=type("X", (), {}))
    b = FakeEntryPoint("same", "b.m:Y", dist="dist-b", load=type("Y", (), {}))
    reg.eps["rfmpose.rankers"] = [a, b]
    reg.get("ranker", "same")
    errors = [error for e, error in reg.check("ranker") if error]
    assert len(errors) == 1 and "dist-a" in errors[0] and "dist-b" in errors[0]


def test_plugin_that_also_self_registers_is_not_a_duplicate(reg):
    def load():
        @reg.register("ranker", "selfreg", aliases=("sr",), origin="acme-pose 1.2.3")
        class SelfReg:
            pass

        return SelfReg

    ep = FakeEntryPoint("selfreg", "acme.r:SelfReg")
    ep.load = load
    reg.eps["rfmpose.rankers"] = [ep]
    cls = reg.get("ranker", "selfreg")
    assert cls.__name__ == "SelfReg"
    assert reg.get("ranker", "sr") is cls  # the decorator's aliases survive


def test_split_spec_errors():
    with pytest.raises(TypeError, match="needs a string 'name'"):
        registry.split_spec({"weight": 1})
    with pytest.raises(TypeError):
        registry.split_spec(3)
