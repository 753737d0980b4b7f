"""Name → factory registries, so that benchmarks, the environment and the command line pick
parts by name and a user adds their own with one decorator."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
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
        self._weights_args: dict[str, str] = {}

    def register(self, name: str, weights_arg: str | None = None) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Class decorator (or decorator of a factory) that registers it under ``name``.

        Args:
            name: The name benchmarks and the command line use.
            weights_arg: The factory's argument that names the file of trained weights it
                loads (its default is the shipped file), so that a benchmark can tell which
                results a retrained part invalidates (:meth:`weights_file`).

        Raises:
            ValueError: another factory already has the name, or has no argument ``weights_arg``.
        """

        def wrap(factory: Callable[..., Any]) -> Callable[..., Any]:
            if name in self._factories and self._factories[name] is not factory:
                raise ValueError(f"a {self.kind} named {name!r} is already registered; pick another name")
            if weights_arg is not None and weights_arg not in inspect.signature(factory).parameters:
                raise ValueError(f"the {self.kind} {name!r} takes no argument {weights_arg!r} (weights_arg)")
            self._factories[name] = factory
            if weights_arg is not None:
                self._weights_args[name] = weights_arg
            return factory

        return wrap

    def weights_file(self, name: str, **kwargs: Any) -> Path | None:
        """The weights file the part ``name`` loads when built with ``kwargs``: the argument
        registered as its ``weights_arg`` if given, else that argument's default; ``None`` for
        a part without trained weights.

        Raises:
            KeyError: no such name.
        """
        self._check(name)
        arg = self._weights_args.get(name)
        if arg is None:
            return None
        value = kwargs.get(arg, inspect.signature(self._factories[name]).parameters[arg].default)
        return None if value in (None, inspect.Parameter.empty) else Path(value)

    def available(self) -> list[str]:
        """The registered names."""
        self._load_builtins()
        return sorted(self._factories)

    def make(self, name: str, **kwargs: Any) -> Any:
        """Build the part registered as ``name`` with ``kwargs``.

        Raises:
            KeyError: no such name; the message lists the registered ones.
        """
        self._check(name)
        return self._factories[name](**kwargs)

    def _check(self, name: str) -> None:
        self._load_builtins()
        if name not in self._factories:
            raise KeyError(f"no {self.kind} named {name!r}; registered: {', '.join(sorted(self._factories))}")
