"""The trained Bayesian UNet as a :class:`~uram_sim.recon.registry.Reconstructor`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uram_sim.memory import retain_freed_heap
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch
from uram_sim.recon.unet import PASS_SCHEDULES, BayesianUNet, UNetConfig, native_bf16

PRECISIONS = ("auto", "fp32", "bf16")
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "agents" / "bayes_unet" / "model.pt"


def load_model(path: str | Path) -> tuple[BayesianUNet, dict]:
    """The network and its saved record (η, S, statistics) from a ``model.pt``."""
    record = load_torch(
        path,
        what="trained Bayesian UNet",
        fix="train one with `uram-sim train recon` (it writes agents/bayes_unet/model.pt)",
    )
    model = BayesianUNet(UNetConfig.from_doc(record["unet"]))
    model.load_state_dict(record["state_dict"])
    model.to(memory_format=torch.channels_last)
    model.eval()
    return model, record


@register_reconstructor("bayes_unet", weights_arg="model_path")
class BayesUNetReconstructor:
    """MC-dropout Bayesian UNet (paper §III): ``samples`` passes in one batch.

    Args:
        model_path: A ``model.pt`` written by ``uram-sim train recon``.
        samples: MC passes S (default: the one stored with the model).
        threads: Torch CPU threads (``None``: leave torch's setting, which the caller owns).
        precision: ``"fp32"``, ``"bf16"`` (the convolutions in bfloat16), or ``"auto"``:
            bfloat16 where the CPU has it in hardware (:func:`~uram_sim.recon.unet.native_bf16`).
        seed: Seed of the MC-dropout masks; :meth:`seed` restarts them (the environment does
            so at every reset, from the episode's seed).
        schedule: How the passes run (:meth:`~uram_sim.recon.unet.BayesianUNet.predict`):
            ``"auto"`` times both ways on the first calls and keeps the faster; every schedule
            gives the same belief.

    Constructing one makes glibc keep freed memory for reuse in this process
    (:func:`~uram_sim.memory.retain_freed_heap`): a prediction otherwise spends a fifth of its
    time faulting in the pages of its activations.
    """

    name = "bayes_unet"

    def __init__(
        self,
        model_path: str | Path = DEFAULT_MODEL,
        samples: int | None = None,
        threads: int | None = None,
        precision: str = "auto",
        seed: int = 0,
        schedule: str = "auto",
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if schedule not in PASS_SCHEDULES:
            raise ValueError(f"schedule must be one of {PASS_SCHEDULES}, got {schedule!r}")
        self.schedule = schedule
        self.bf16 = precision == "bf16" or (precision == "auto" and native_bf16())
        if threads is not None:
            torch.set_num_threads(threads)
        retain_freed_heap()
        self.model, record = load_model(model_path)
        self.eta = float(record["eta"])
        self.samples = int(samples or record.get("samples", 10))
        # its own generator: with torch's global one an episode's masks depended on what the
        # process had drawn before (other episodes in the same benchmark worker)
        self.generator = torch.Generator()
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart the MC-dropout masks from ``seed``."""
        self.generator.manual_seed(int(seed))

    def reconstruct(self, observation: Observation) -> Belief:
        x = torch.from_numpy(observation.network_input())
        mean, epistemic, aleatoric = self.model.predict(
            x, self.samples, bf16=self.bf16, generator=self.generator, schedule=self.schedule
        )
        return Belief(
            mean.numpy().astype(np.float32),
            epistemic.numpy().astype(np.float32),
            aleatoric.numpy().astype(np.float32),
            eta=self.eta,
        )
