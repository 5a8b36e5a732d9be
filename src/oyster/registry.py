"""Name → factory registries for pluggable components.

One small :class:`Registry` per kind of component. Built-in components are registered by explicit
imports in :mod:`oyster._builtins` (called on first lookup), so whether a name is known never
depends on which modules the caller happened to import. Third-party packages add components
through the ``oyster.plugins`` entry-point group: each entry point names a module (or a callable
taking no argument) that registers its components when loaded; plugins are loaded lazily, once, on
the first lookup of any registry.

Example::

    from oyster.registry import LABELERS

    @LABELERS.register("my_labeler")
    class MyLabeler: ...

    labeler = LABELERS.build("my_labeler", eps=0.3)
"""

from __future__ import annotations

import difflib
import threading
import types
from collections.abc import Callable, Iterable, Iterator
from importlib.metadata import entry_points
from typing import Any, TypeVar

from oyster.errors import ConfigError, RegistryError

T = TypeVar("T", bound=Callable[..., Any])

PLUGIN_GROUP = "oyster.plugins"

_load_lock = threading.RLock()
_builtins_loaded = False
_plugins_loaded = False


def _ensure_loaded() -> None:
    """Import the built-in components, then the entry-point plugins, exactly once."""
    global _builtins_loaded, _plugins_loaded
    if _builtins_loaded and _plugins_loaded:
        return
    with _load_lock:
        if not _builtins_loaded:
            _builtins_loaded = True
            from oyster import _builtins

            _builtins.register_all()
        if not _plugins_loaded:
            _plugins_loaded = True
            load_plugins()


def load_plugins(group: str = PLUGIN_GROUP) -> list[str]:
    """Load every entry point of ``group``; return the names loaded.

    An entry point may point at a module (importing it registers its components) or at a callable,
    which is called with no argument. A plugin that fails to import raises a ``ConfigError`` naming
    the entry point, instead of a bare traceback from inside the plugin.
    """
    loaded = []
    for ep in entry_points(group=group):
        try:
            obj = ep.load()
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            raise RegistryError(
                f"oyster plugin {ep.name!r} ({ep.value}) from entry-point group {group!r} "
                f"failed to load: {type(exc).__name__}: {exc}"
            ) from exc
        if callable(obj) and not isinstance(obj, types.ModuleType):
            obj()
        loaded.append(ep.name)
    return loaded


def import_modules(modules: Iterable[str], where: str = "--import") -> list[str]:
    """Import each module of ``modules`` (their import registers plug-in components).

    The way to use a component without packaging it: ``oyster --import mypkg.labelers label ...``
    or a config's top-level ``imports: [mypkg.labelers]``. A module that fails to import raises a
    ``ConfigError`` naming ``where`` and the module.
    """
    import importlib

    done = []
    for name in modules:
        try:
            importlib.import_module(str(name))
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            raise ConfigError(f"{where}: cannot import module {name!r} "
                              f"({type(exc).__name__}: {exc})") from exc
        done.append(str(name))
    return done


class Registry:
    """A named mapping from component names to factories (classes or functions).

    Args:
        kind: what the registry holds, used in error messages (``"source"``, ``"labeler"``…).
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._factories: dict[str, Callable[..., Any]] = {}

    def register(self, name: str, factory: Callable[..., Any] | None = None) -> Any:
        """Register ``factory`` under ``name``; usable as a decorator.

        ``@REG.register("name")`` decorates a class or function; ``REG.register("name", f)``
        registers directly. Raises ``RegistryError`` if the name is already taken.
        """
        if not isinstance(name, str) or not name:
            raise RegistryError(f"{self.kind} names must be non-empty strings, got {name!r}")

        def decorate(obj: T) -> T:
            if name in self._factories and self._factories[name] is not obj:
                raise RegistryError(
                    f"{self.kind} {name!r} is already registered "
                    f"(by {_qualname(self._factories[name])}); pick another name"
                )
            self._factories[name] = obj
            return obj

        if factory is not None:
            return decorate(factory)
        return decorate

    def unregister(self, name: str) -> None:
        """Remove ``name`` (for tests and plugins that replace a component)."""
        self._factories.pop(name, None)

    def get(self, name: str) -> Callable[..., Any]:
        """The factory registered as ``name``.

        Raises ``RegistryError`` naming this registry, every registered name, and the closest one.
        """
        _ensure_loaded()
        try:
            return self._factories[name]
        except (KeyError, TypeError):
            pass
        names = sorted(self._factories)
        close = difflib.get_close_matches(str(name), names, n=1, cutoff=0.5)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise RegistryError(
            f"{name!r} is not a registered {self.kind}.{hint} "
            f"Registered {self.kind}s: {', '.join(names) or '(none)'}."
        )

    def build(self, name: str, /, **kwargs: Any) -> Any:
        """Call the factory registered as ``name`` with ``kwargs``.

        The arguments are checked against the factory's signature first: an unknown or missing
        parameter is a ``ConfigError`` naming the component, the parameter, the closest accepted
        name and every accepted one, before any work starts.
        """
        factory = self.get(name)
        check_arguments(factory, kwargs, f"{self.kind} {name!r}")
        return factory(**kwargs)

    def names(self) -> list[str]:
        """Sorted registered names (built-ins and plugins loaded)."""
        _ensure_loaded()
        return sorted(self._factories)

    def __contains__(self, name: object) -> bool:
        _ensure_loaded()
        return name in self._factories

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._factories)})"


def check_arguments(factory: Callable[..., Any], kwargs: dict[str, Any], what: str) -> None:
    """Raise ``ConfigError`` unless ``factory(**kwargs)`` binds to its signature.

    The message names ``what`` (e.g. ``"labeler 'dbscan'"``), the unknown or missing parameter,
    the closest accepted name, and every accepted one. Factories without a readable signature
    (some builtins) are not checked.
    """
    import inspect

    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return
    try:
        sig.bind(**kwargs)
    except TypeError as exc:
        params = sig.parameters.values()
        accepted = [p.name for p in params
                    if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        unknown = [k for k in kwargs if k not in accepted]
        hint = ""
        if unknown and not any(p.kind is p.VAR_KEYWORD for p in params):
            # A shared prefix (eps / epsilon) says more than an edit distance.
            close = [a for a in accepted if unknown[0].startswith(a) or a.startswith(unknown[0])]
            close = close or difflib.get_close_matches(unknown[0], accepted, n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            problem = f"unknown parameter(s) {unknown}"
        else:
            problem = str(exc)
        raise ConfigError(f"{what}: {problem}.{hint} Accepted parameters: "
                          f"{', '.join(accepted) or '(none)'}") from None
    check_types(factory, kwargs, what)


def _type_hints(factory: Callable[..., Any]) -> dict[str, Any]:
    """The annotations of ``factory``'s parameters (a class: its ``__init__``'s), resolved; ``{}``
    when they cannot be resolved (a forward reference to a name not importable here)."""
    import inspect
    import typing

    target = factory.__init__ if inspect.isclass(factory) else factory  # type: ignore[misc]
    try:
        return typing.get_type_hints(target)
    except Exception:  # noqa: BLE001 - resolve what can be resolved, one parameter at a time
        pass
    out: dict[str, Any] = {}
    namespace = getattr(target, "__globals__", {})
    for name, ann in getattr(target, "__annotations__", {}).items():
        try:
            out[name] = eval(ann, dict(namespace)) if isinstance(ann, str) else ann  # noqa: S307
        except Exception:  # noqa: BLE001 - an unresolvable annotation is not checked
            continue
    return out


def _matches(value: Any, hint: Any) -> bool:
    """Whether ``value`` (as parsed from JSON/YAML) fits the annotation ``hint``.

    Checked: ``int``, ``float`` (an int is accepted), ``bool``, ``str``, ``None``, ``Literal``,
    unions / ``Optional``, ``list`` / ``tuple`` / ``Sequence`` (their items too) and ``dict`` /
    ``Mapping``. Any other annotation (a class the factory coerces itself, ``Any``) accepts
    everything: this check refuses only what is certainly wrong.
    """
    import collections.abc as abc
    import types
    import typing

    if hint is Any:
        return True
    if hint is type(None) or hint is None:
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if origin is typing.Union or origin is types.UnionType:
        return any(_matches(value, a) for a in args)
    if origin in (list, tuple, abc.Sequence) or hint in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(args) == len(value) and all(map(_matches, value, args))
        item = args[0] if args else Any
        return all(_matches(v, item) for v in value)
    if origin in (dict, abc.Mapping) or hint is dict:
        return isinstance(value, abc.Mapping)
    return True



def _describe(hint: Any) -> str:
    """``float``, ``int | None``, ``Literal['a', 'b']``: an annotation as written."""
    import typing

    if isinstance(hint, type) and not typing.get_args(hint):
        return hint.__name__
    return str(hint).replace("typing.", "").replace("NoneType", "None")


def check_types(factory: Callable[..., Any], kwargs: dict[str, Any], what: str) -> None:
    """Raise ``ConfigError`` when a value of ``kwargs`` does not fit ``factory``'s annotation of
    that parameter (:func:`_matches`), naming ``what``, the parameter, the expected type and the
    value given: ``labeler 'dbscan': parameter 'eps' must be float, got 'big' (str)``."""
    hints = _type_hints(factory)
    for name, value in kwargs.items():
        hint = hints.get(name, Any)
        if not _matches(value, hint):
            raise ConfigError(f"{what}: parameter {name!r} must be {_describe(hint)}, got "
                              f"{value!r} ({type(value).__name__})")


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


SOURCES = Registry("source")
LABELERS = Registry("labeler")
TRACKERS = Registry("tracker")
REFINERS = Registry("refiner")
DETECTORS = Registry("detector")

__all__ = [
    "Registry",
    "SOURCES",
    "LABELERS",
    "TRACKERS",
    "REFINERS",
    "DETECTORS",
    "check_arguments",
    "check_types",
    "import_modules",
    "load_plugins",
    "PLUGIN_GROUP",
]
