"""Name → factory registries, so that benchmarks, the environment and the command line pick
parts by name and a user adds their own with one decorator."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class Registry:
    """Factories of one kind of part, by name.

    Args:
        kind: What the factories make, for messages (``"planner"``).
        load_builtins: Imports the modules whose decorators register the built-in parts;
            called before every lookup, so that heavy imports happen only when needed.
    """

    def __init__(self, kind: str, load_builtins: Callable[[], None]) -> None:
        self.kind = kind
        self._load_builtins = load_builtins
        self._factories: dict[str, Callable[..., Any]] = {}

    def register(self, name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Class decorator (or decorator of a factory) that registers it under ``name``.

        Raises:
            ValueError: another factory already has the name.
        """

        def wrap(factory: Callable[..., Any]) -> Callable[..., Any]:
            if name in self._factories and self._factories[name] is not factory:
                raise ValueError(f"a {self.kind} named {name!r} is already registered; pick another name")
            self._factories[name] = factory
            return factory

        return wrap

    def available(self) -> list[str]:
        """The registered names."""
        self._load_builtins()
        return sorted(self._factories)

    def make(self, name: str, **kwargs: Any) -> Any:
        """Build the part registered as ``name`` with ``kwargs``.

        Raises:
            KeyError: no such name; the message lists the registered ones.
        """
        self._load_builtins()
        if name not in self._factories:
            raise KeyError(f"no {self.kind} named {name!r}; registered: {', '.join(sorted(self._factories))}")
        return self._factories[name](**kwargs)
