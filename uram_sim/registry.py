"""Name → factory registries, so that benchmarks, the environment and the command line pick
parts by name and a user adds their own with one decorator."""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any


class Registry:
    """Factories of one kind of part, by name.

    Every lookup takes a *spec*: a registered name, or ``name@path`` for that part with other
    trained weights (its ``weights_arg`` set to ``path``), such as a fresh training run set
    beside the shipped one (``bayes_unet@runs/unet/model.pt``, ``ppo@runs/ppo/model.zip``).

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

    def resolve(self, spec: str, **kwargs: Any) -> tuple[str, dict[str, Any]]:
        """The registered name a spec names, and ``kwargs`` with the weights file it gives.

        Raises:
            KeyError: no such name.
            ValueError: ``name@path`` for a part without trained weights, or weights given
                both in the spec and in ``kwargs``.
        """
        name, at, path = spec.partition("@")
        self._check(name)
        if not at:
            return name, kwargs
        arg = self._weights_args.get(name)
        if arg is None:
            raise ValueError(f"{spec!r}: the {self.kind} {name!r} has no trained weights to load; write {name!r}")
        if not path:
            raise ValueError(f"{spec!r}: the {self.kind} {name!r} needs a weights file after '@'; write '{name}@PATH'")
        if arg in kwargs:
            raise ValueError(f"{spec!r}: its weights are also given as {arg}={kwargs[arg]!r}; give them once")
        return name, {**kwargs, arg: path}

    def weights_file(self, spec: str, **kwargs: Any) -> Path | None:
        """The weights file the part a spec names loads when built with ``kwargs``: the spec's
        path or the argument registered as its ``weights_arg`` if given, else that argument's
        default; ``None`` for a part without trained weights.

        Raises:
            KeyError: no such name.
        """
        name, kwargs = self.resolve(spec, **kwargs)
        arg = self._weights_args.get(name)
        if arg is None:
            return None
        value = kwargs.get(arg, inspect.signature(self._factories[name]).parameters[arg].default)
        return None if value in (None, inspect.Parameter.empty) else Path(value)

    def code_digest(self, spec: str) -> str:
        """SHA-256 over the source of the part ``name``: the module that defines its factory and
        every module of the same top-level package it imports, at module level or inside a
        function, transitively (:func:`source_digest`). The registry's own loader of the
        built-in parts is not followed, so one part's digest does not cover the others'.

        Raises:
            KeyError: no such name.
        """
        name, _ = self.resolve(spec)
        return source_digest(self._factories[name].__module__, skip=(self.loader,))

    def code_modules(self, name: str) -> list[str]:
        """The modules :meth:`code_digest` covers for the part ``name``."""
        self._check(name)
        return sorted(source_modules(self._factories[name].__module__, skip=(self.loader,)))

    @property
    def loader(self) -> tuple[str, str]:
        """``(module, function)`` of the loader that imports the built-in parts, for the
        ``skip`` of :func:`source_digest`."""
        return self._load_builtins.__module__, self._load_builtins.__name__

    def available(self) -> list[str]:
        """The registered names."""
        self._load_builtins()
        return sorted(self._factories)

    def make(self, spec: str, **kwargs: Any) -> Any:
        """Build the part a spec names with ``kwargs``.

        Raises:
            KeyError: no such name; the message lists the registered ones.
            ValueError: see :meth:`resolve`.
        """
        name, kwargs = self.resolve(spec, **kwargs)
        return self._factories[name](**kwargs)

    def _check(self, name: str) -> None:
        self._load_builtins()
        if name not in self._factories:
            raise KeyError(f"no {self.kind} named {name!r}; registered: {', '.join(sorted(self._factories))}")


def source_digest(module: str, skip: tuple[tuple[str, str], ...] = ()) -> str:
    """SHA-256 over the code of :func:`source_modules`: each file's syntax tree without its
    docstrings and without the arguments of its ``raise`` statements (comments and layout are
    not in it either), so an edit to the documentation or to an error's message does not count
    as a change of code: neither changes a result. Files are read anew when they change on disk."""
    h = hashlib.sha256()
    for name, path in sorted(source_modules(module, skip).items()):
        stat = path.stat()
        h.update(name.encode() + b"\0" + _code_of(path, stat.st_mtime_ns, stat.st_size) + b"\0")
    return h.hexdigest()


@functools.lru_cache(maxsize=1024)
def _code_of(path: Path, mtime_ns: int, size: int) -> bytes:
    """The syntax tree of a source file without its docstrings and its errors' messages, as text."""
    tree = ast.parse(path.read_bytes())
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
            node.exc.args, node.exc.keywords = [], []  # what is raised stays code, what it says is not
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree).encode()


def source_modules(module: str, skip: tuple[tuple[str, str], ...] = ()) -> dict[str, Path]:
    """Source file by module name: ``module``, its parent packages and every module of its
    top-level package that they import, transitively. Imports are read from the source, so
    those made inside functions count too; ``skip`` holds ``(module, function)`` pairs,
    functions whose imports are not followed. A module without a source file (``__main__`` of an interactive
    session) has none."""
    root = module.split(".")[0]
    found: dict[str, Path] = {}
    pending = [module]
    while pending:
        name = pending.pop()
        if name in found:
            continue
        origin = _source_file(name)
        if origin is None:
            continue
        found[name] = origin
        parts = name.split(".")
        pending += [".".join(parts[:k]) for k in range(1, len(parts))]  # importing it runs its packages
        package = name if origin.name == "__init__.py" else ".".join(parts[:-1])
        skipped = next((function for owner, function in skip if owner == name), None)
        stat = origin.stat()
        imported = _file_imports(origin, stat.st_mtime_ns, stat.st_size, package, skipped)
        pending += [m for m in imported if m.split(".")[0] == root]
    return found


@functools.lru_cache(maxsize=1024)
def _file_imports(path: Path, mtime_ns: int, size: int, package: str, skip_function: str | None) -> tuple[str, ...]:
    """:func:`_imports` of a source file, parsed once per version of the file (a benchmark asks
    for the same parts' code for every one of its episodes)."""
    return tuple(_imports(path.read_bytes(), package, skip_function))


def _source_file(module: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, AttributeError, ValueError):  # a name imported from a module, not a module
        return None
    origin = getattr(spec, "origin", None)
    return Path(origin) if origin and origin.endswith(".py") else None


def _imports(source: bytes, package: str, skip_function: str | None) -> list[str]:
    """Modules (and ``module.name`` candidates of ``from module import name``) a source imports."""
    tree = ast.parse(source)
    skipped = {
        id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == skip_function for n in ast.walk(f)
    }
    found = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found += [base] + [f"{base}.{a.name}" for a in node.names]
    return found
