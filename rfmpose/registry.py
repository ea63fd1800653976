"""One registry for every swappable component: encoders, pose parameterisations, integrators,
rankers, aggregators, data modules, estimators, named models and training recipes (among others:
:data:`KINDS`).

Components register by kind and name::

    from rfmpose.registry import register

    @register("aggregator", "trimmed_mean", aliases=("tmean",))
    class TrimmedMean: ...

and are built from plain specs (a name, or a mapping with a ``name`` key plus keyword
arguments), which is what the Hydra configs hold::

    build("aggregator", {"name": "trimmed_mean", "trim": 0.1})

Built-in components are imported lazily, the first time their kind is looked up, so that
``rfmpose --help`` never imports torch. Third-party plugins declare entry points, one group per
kind (``rfmpose.encoders``, ``rfmpose.pose``, ...). Discovery reads only the distribution
metadata; a plugin's module is imported when its name is first built, so a broken plugin breaks
its own name and nothing else.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Callable

from rfmpose.config import to_plain as _plain

#: Component kinds and the modules holding their built-in implementations.
BUILTIN_MODULES: dict[str, tuple[str, ...]] = {
    "encoder": ("rfmpose.models.encoders",),
    "pose": ("rfmpose.geometry.pose",),
    "integrator": ("rfmpose.sampling.integrators",),
    "ranker": ("rfmpose.inference.rankers",),
    "aggregator": ("rfmpose.inference.aggregators",),
    "datamodule": ("rfmpose.data.datamodules",),
    "estimator": ("rfmpose.inference.estimators",),
    "size_head": ("rfmpose.models.size_heads",),
    "exploration": ("rfmpose.training.ppo.exploration",),
    "mask_noise": ("rfmpose.data.noise",),
    "cloud_filter": ("rfmpose.inference.filters",),
    "scorer": ("rfmpose.models.scorer",),
    "named_model": ("rfmpose.inference.named_models",),
    "recipe": ("rfmpose.training.fm", "rfmpose.training.ppo.module", "rfmpose.training.scorer"),
}

#: Entry-point group of each kind.
ENTRY_POINT_GROUPS: dict[str, str] = {
    "encoder": "rfmpose.encoders",
    "pose": "rfmpose.pose",
    "integrator": "rfmpose.integrators",
    "ranker": "rfmpose.rankers",
    "aggregator": "rfmpose.aggregators",
    "datamodule": "rfmpose.datamodules",
    "estimator": "rfmpose.estimators",
    "size_head": "rfmpose.size_heads",
    "exploration": "rfmpose.explorations",
    "mask_noise": "rfmpose.mask_noise",
    "cloud_filter": "rfmpose.cloud_filters",
    "scorer": "rfmpose.scorers",
    "named_model": "rfmpose.named_models",
    "recipe": "rfmpose.recipes",
}

#: Entry-point group under which a plugin names its Hydra config package.
CONFIG_ENTRY_POINT_GROUP = "rfmpose.configs"

KINDS: tuple[str, ...] = tuple(BUILTIN_MODULES)

BUILTIN_ORIGIN = "built-in"


class RegistryError(LookupError):
    """A lookup miss, a duplicate name or a plugin that failed to load."""


@dataclass
class Entry:
    """One registered component.

    Attributes:
        kind: Component kind, one of :data:`KINDS`.
        name: Canonical name.
        aliases: Other names that resolve to this entry.
        origin: ``"built-in"`` or ``"<distribution> <version>"`` for plugins.
        obj: The class or factory, or None while an entry-point plugin is not yet imported.
        entry_point: ``module:attr`` of a plugin, if it came from an entry point.
        error: Why the plugin failed to load, once it has been tried and failed.
    """

    kind: str
    name: str
    aliases: tuple[str, ...] = ()
    origin: str = BUILTIN_ORIGIN
    obj: Any = None
    entry_point: str | None = None
    error: str | None = None
    _ep: Any = field(default=None, repr=False)

    @property
    def qualname(self) -> str:
        """``module.Class`` of the component, or the entry-point target if not loaded."""
        if self.obj is not None:
            return f"{self.obj.__module__}.{self.obj.__qualname__}"
        return self.entry_point or "?"


class Registry:
    """Components by kind and name, with aliases, lazy built-ins and entry-point plugins."""

    def __init__(self) -> None:
        self._entries: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
        self._aliases: dict[str, dict[str, str]] = {k: {} for k in KINDS}
        self._builtins_loaded: set[str] = set()
        self._plugins_discovered: set[str] = set()

    # -- registration ------------------------------------------------------------------------
    def _check_kind(self, kind: str) -> None:
        if kind not in self._entries:
            raise RegistryError(f"unknown component kind {kind!r}; kinds are: {', '.join(KINDS)}")

    def register(
        self, kind: str, name: str, aliases: Iterable[str] = (), origin: str | None = None
    ) -> Callable[[Any], Any]:
        """Decorator registering a class or factory under ``kind`` and ``name``.

        Args:
            kind: Component kind.
            name: Canonical name, unique within the kind.
            aliases: Extra names for the same component.
            origin: Where it comes from; defaults to built-in for rfmpose's own modules and to
                the defining module otherwise.

        Raises:
            RegistryError: If the name or an alias is taken by another component.
        """
        self._check_kind(kind)

        def decorator(obj: Any) -> Any:
            module = getattr(obj, "__module__", "") or ""
            who = origin or (BUILTIN_ORIGIN if module.startswith("rfmpose.") else f"module {module}")
            if who != BUILTIN_ORIGIN and kind not in self._builtins_loaded:
                self._ensure_loaded(kind)  # so that a clash with a reserved built-in name shows
            self._add(Entry(kind, name, tuple(aliases), who, obj))
            return obj

        return decorator

    def _add(self, entry: Entry) -> None:
        kind = entry.kind
        # A plugin may register itself with the decorator and through its entry point: the same
        # object under the same name is not a conflict.
        for key in (entry.name, *entry.aliases):
            owner = self._resolve_name(kind, key)
            if owner is None:
                continue
            if owner.obj is not None and owner.obj is entry.obj:
                continue
            if owner.obj is None and owner.name == entry.name and owner.origin != BUILTIN_ORIGIN:
                # The object of a discovered entry point is being registered by its own import.
                owner.obj = entry.obj
                owner.aliases = tuple(dict.fromkeys((*owner.aliases, *entry.aliases)))
                for alias in entry.aliases:
                    self._aliases[kind][alias] = owner.name
                return
            raise RegistryError(
                f"duplicate {kind} name {key!r}: registered by {owner.origin} "
                f"({owner.qualname}) and again by {entry.origin} ({entry.qualname})"
                + ("; built-in names are reserved" if owner.origin == BUILTIN_ORIGIN else "")
            )
        existing = self._entries[kind].get(entry.name)
        if existing is not None and existing.obj is entry.obj:
            return
        self._entries[kind][entry.name] = entry
        for alias in entry.aliases:
            self._aliases[kind][alias] = entry.name

    def _resolve_name(self, kind: str, name: str) -> Entry | None:
        canonical = self._aliases[kind].get(name, name)
        return self._entries[kind].get(canonical)

    # -- loading -------------------------------------------------------------------------------
    def _ensure_loaded(self, kind: str) -> None:
        self._check_kind(kind)
        if kind not in self._builtins_loaded:
            for module in BUILTIN_MODULES[kind]:
                importlib.import_module(module)
            self._builtins_loaded.add(kind)
        if kind not in self._plugins_discovered:
            self._plugins_discovered.add(kind)
            self._discover(kind)

    def _discover(self, kind: str) -> None:
        """Add entry-point plugins of ``kind`` from metadata, without importing them."""
        for ep in _entry_points(ENTRY_POINT_GROUPS[kind]):
            dist = getattr(ep, "dist", None)
            origin = f"{dist.name} {dist.version}" if dist is not None else f"entry point {ep.value}"
            entry = Entry(kind, ep.name, (), origin, None, ep.value, _ep=ep)
            owner = self._resolve_name(kind, ep.name)
            if owner is not None:
                if owner.entry_point == ep.value:
                    continue  # the same distribution seen twice on sys.path
                msg = (
                    f"duplicate {kind} name {ep.name!r}: registered by {owner.origin} "
                    f"({owner.qualname}) and again by {origin} ({ep.value})"
                    + ("; built-in names are reserved" if owner.origin == BUILTIN_ORIGIN else "")
                )
                # Keep the first owner usable; the conflicting plugin answers with the error.
                self._entries[kind].setdefault(f"{ep.name}@{origin}", entry).error = msg
                continue
            self._entries[kind][ep.name] = entry

    def _load_plugin(self, entry: Entry) -> Any:
        if entry.error is not None:
            raise RegistryError(entry.error)
        try:
            obj = entry._ep.load()
        except (Exception, SystemExit) as exc:  # any import-time failure of third-party code
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            entry.error = (
                f"{entry.kind} plugin {entry.name!r} from {entry.origin} failed to import "
                f"({entry.entry_point}): {type(exc).__name__}: {reason}"
            )
            raise RegistryError(entry.error) from exc
        entry.obj = obj
        return obj

    # -- lookup --------------------------------------------------------------------------------
    def get(self, kind: str, name: str) -> Any:
        """The class or factory registered as ``name`` (or an alias) under ``kind``.

        Raises:
            RegistryError: Naming the kind, the missing name and every available name.
        """
        self._ensure_loaded(kind)
        entry = self._resolve_name(kind, name)
        if entry is None:
            available = ", ".join(self.names(kind)) or "(none)"
            raise RegistryError(f"no {kind} named {name!r}; available {kind}s: {available}")
        if entry.obj is None:
            return self._load_plugin(entry)
        return entry.obj

    def build(self, kind: str, spec: str | Mapping[str, Any], **overrides: Any) -> Any:
        """Instantiate a component from a spec.

        Args:
            kind: Component kind.
            spec: A name, or a mapping with a ``name`` key and keyword arguments.
            **overrides: Keyword arguments that take precedence over the spec's.

        Raises:
            RegistryError: For an unknown name.
            TypeError: For keyword arguments the component does not accept, naming them.
        """
        name, kwargs = split_spec(spec)
        kwargs.update(overrides)
        factory = self.get(kind, name)
        _check_kwargs(kind, name, factory, kwargs)
        return factory(**kwargs)

    def names(self, kind: str) -> list[str]:
        """Canonical names of every component of ``kind``, sorted."""
        self._ensure_loaded(kind)
        return sorted(n for n, e in self._entries[kind].items() if "@" not in n)

    def entries(self, kind: str | None = None) -> list[Entry]:
        """Every entry (of one kind, or of all kinds), sorted by kind and name."""
        kinds = [kind] if kind else list(KINDS)
        out: list[Entry] = []
        for k in kinds:
            self._ensure_loaded(k)
            out.extend(e for _, e in sorted(self._entries[k].items()))
        return out

    def check(self, kind: str | None = None) -> list[tuple[Entry, str | None]]:
        """Import every plugin and return ``(entry, error or None)`` for every entry."""
        results = []
        for entry in self.entries(kind):
            error = None
            if entry.obj is None:
                try:
                    self._load_plugin(entry)
                except RegistryError as exc:
                    error = str(exc)
            results.append((entry, error))
        return results

    def unregister(self, kind: str, name: str) -> None:
        """Remove a non-built-in entry (for tests and interactive development)."""
        entry = self._resolve_name(kind, name)
        if entry is None:
            return
        if entry.origin == BUILTIN_ORIGIN:
            raise RegistryError(f"built-in {kind} {name!r} cannot be unregistered")
        del self._entries[kind][entry.name]
        for alias in entry.aliases:
            self._aliases[kind].pop(alias, None)


def _entry_points(group: str) -> list[Any]:
    return list(metadata.entry_points(group=group))


def split_spec(spec: str | Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """Split a component spec into its name and keyword arguments.

    Args:
        spec: ``"name"`` or ``{"name": ..., **kwargs}`` (an OmegaConf DictConfig works too).

    Raises:
        TypeError: If the spec is neither, or the mapping lacks a string ``name``.
    """
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, Mapping) or hasattr(spec, "items"):
        kwargs = {str(k): _plain(v) for k, v in spec.items()}
        name = kwargs.pop("name", None)
        if not isinstance(name, str):
            raise TypeError(f"component spec {dict(kwargs)!r} needs a string 'name' key")
        return name, kwargs
    raise TypeError(f"component spec must be a name or a mapping with 'name', got {spec!r}")



def _check_kwargs(kind: str, name: str, factory: Any, kwargs: Mapping[str, Any]) -> None:
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return
    params = sig.parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return
    accepted = {p.name for p in params if p.kind is not inspect.Parameter.POSITIONAL_ONLY}
    unknown = sorted(set(kwargs) - accepted)
    if unknown:
        raise TypeError(
            f"{kind} {name!r} got unknown option(s) {', '.join(unknown)}; "
            f"it accepts: {', '.join(sorted(accepted)) or '(none)'}"
        )


#: The process-wide registry.
REGISTRY = Registry()

register = REGISTRY.register
get = REGISTRY.get
build = REGISTRY.build
names = REGISTRY.names
entries = REGISTRY.entries
check = REGISTRY.check
