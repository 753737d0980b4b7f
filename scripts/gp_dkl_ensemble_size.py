"""Session 35's experiment: how many members GP-DKL's deep ensemble needs.

Since session 35 the shipped GP-DKL (``gp_dkl``) is the equal mixture of the posteriors of five
deep-kernel GPs pretrained alike from seeds 0–4 (:class:`~uram_sim.recon.gp_dkl.GPDKLEnsembleReconstructor`).
This scores, on the same masks, each member alone (``gp_dkl_m<k>``), the mixtures of the first
2 and 3 members (``gp_dkl_first<n>``), the whole ensemble and the plain GP, at the headline
settings (2 % i.i.d. and 1 km flights, full geometry; ``paired.csv``: each reconstructor minus
the others). The numbers are in ``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_ensemble_size.py --max-maps 60 --out-dir runs/dkl-ensemble-size
"""

from __future__ import annotations

import functools

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.gp_dkl import DEFAULT_MODEL, GPDKLEnsembleReconstructor, GPDKLReconstructor, gp_dkl_members
from uram_sim.recon.registry import register_reconstructor

MIXTURE_SIZES = (2, 3)


def first_members(count: int, model_path=DEFAULT_MODEL) -> GPDKLEnsembleReconstructor:
    """The shipped reconstructor restricted to the first ``count`` members of ``model_path``."""
    rec = GPDKLEnsembleReconstructor(model_path)
    if count > len(rec.members):
        raise ValueError(f"{model_path} holds {len(rec.members)} members: cannot mix the first {count}")
    rec.members, rec.name = rec.members[:count], f"gp_dkl_first{count}"
    return rec


def one_member(member: int, model_path=DEFAULT_MODEL) -> GPDKLReconstructor:
    rec = GPDKLReconstructor(model_path, member=member)
    rec.name = f"gp_dkl_m{member}"
    return rec


MEMBERS = len(gp_dkl_members(DEFAULT_MODEL))
for _k in range(MEMBERS):
    register_reconstructor(f"gp_dkl_m{_k}", weights_arg="model_path")(functools.partial(one_member, _k))
for _n in MIXTURE_SIZES:
    register_reconstructor(f"gp_dkl_first{_n}", weights_arg="model_path")(functools.partial(first_members, _n))


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    args = parser.parse_args()
    names = (
        "gp_dkl",
        *(f"gp_dkl_first{n}" for n in MIXTURE_SIZES if n < MEMBERS),
        *(f"gp_dkl_m{k}" for k in range(MEMBERS)),
        "gp",
    )
    run_and_report(OfflineBenchConfig.headline(args.dataset, names, args.max_maps), args.out_dir)


if __name__ == "__main__":
    main()
