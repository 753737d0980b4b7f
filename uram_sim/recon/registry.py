"""The :class:`Reconstructor` protocol and the registry that picks reconstructors by name.

A user adds their own in a few lines::

    from uram_sim.recon import Belief, register_reconstructor

    @register_reconstructor("mean")
    class MeanReconstructor:
        name = "mean"
        def reconstruct(self, obs):
            m = obs.radio[obs.radio_observed].mean() if obs.radio_observed.any() else 0.5
            full = np.full(obs.radio.shape, m, dtype=np.float32)
            return Belief(full, np.zeros_like(full), np.full_like(full, 0.01))
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from uram_sim.recon.belief import Belief, Observation
from uram_sim.registry import Registry


@runtime_checkable
class Reconstructor(Protocol):
    """Turns an :class:`Observation` into a :class:`Belief` on the same grid.

    A reconstructor that draws random numbers (MC dropout, for one) should own its
    generator and may offer ``seed(seed: int) -> None``: the environment calls it at every
    reset, so an episode's belief depends only on the episode's seed.
    """

    name: str

    def reconstruct(self, observation: Observation) -> Belief: ...


def _load_builtins() -> None:
    # importing the modules registers them; kept lazy so that torch loads only when needed
    from uram_sim.recon import baselines, bayes_unet, gp_att, gp_dkl, spectrum_surveying  # noqa: F401


RECONSTRUCTORS = Registry("reconstructor", _load_builtins)


def register_reconstructor(
    name: str, weights_arg: str | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Class decorator (or decorator of a factory) that registers a reconstructor under ``name``;
    ``weights_arg`` names its argument holding a trained weights file (``model_path`` for the
    built-in networks; see :meth:`~uram_sim.registry.Registry.register`)."""
    return RECONSTRUCTORS.register(name, weights_arg)


def available_reconstructors() -> list[str]:
    """Names of the registered reconstructors."""
    return RECONSTRUCTORS.available()


def make_reconstructor(spec: str, **kwargs: Any) -> Reconstructor:
    """The reconstructor a spec names, built with ``kwargs``.

    ``spec`` is a registered name, or ``name@path`` for that reconstructor with other weights
    (``model_path=path``), such as a fresh training run set beside the shipped one.

    Raises:
        KeyError: no such name; the message lists the registered ones.
        ValueError: ``name@path`` for a reconstructor without weights.
    """
    return RECONSTRUCTORS.make(spec, **kwargs)


def reconstructor_weights_file(spec: str, **kwargs: Any) -> Path | None:
    """The weights file the reconstructor a spec names loads (``None``: it has none)."""
    return RECONSTRUCTORS.weights_file(spec, **kwargs)
