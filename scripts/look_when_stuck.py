"""How much budget do episodes strand by ending stuck, and what would a fresh depth frame
change? An episode ends stuck when the PRM finds no candidate whose segment lies in
known-free space; the camera takes no frame until the drone has moved 8 m, so a short last
step can leave it where it knows too little. This flies the first transmitter of each
evaluation scene in MuJoCo with the Bayesian UNet twice: as the benchmark flies it, and with
one depth frame taken where the drone is whenever no candidate is valid (then drawn again).
It prints the mean RMSE of each, their paired difference with its 95 % CI, the stuck
endings and the distance flown. A diagnostic: the product's environment is not changed.

    MUJOCO_GL=egl .venv/bin/python scripts/look_when_stuck.py --planner lawnmower --budget-km 2
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from uram_sim.bench.paired import ci95
from uram_sim.envs import RadioMappingConfig, RadioMappingEnv
from uram_sim.envs.rollout import run_episode
from uram_sim.planning.planners import make_planner


class LookWhenStuck(RadioMappingEnv):
    """The environment with one more depth frame whenever the candidates run out."""

    def _new_candidates(self) -> None:
        super()._new_candidates()
        if not self.candidates.valid.any():
            self._fuse([self._sim.camera.capture(self._sim.data, float(self._sim.data.time))])
            super()._new_candidates()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--planner", default="lawnmower")
    parser.add_argument("--budget-km", type=float, default=1.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = RadioMappingConfig(budget_km=args.budget_km, split="eval", reconstructor="bayes_unet")
    results = {}
    for name, env_class in (("as flown", RadioMappingEnv), ("look when stuck", LookWhenStuck)):
        env = env_class(cfg)
        first: dict[str, dict] = {}
        for ep in env.episodes:  # each scene's first transmitter
            first.setdefault(ep["scene"], ep)
        planner = make_planner(args.planner)
        results[name] = [run_episode(env, planner, seed=int(ep["seed"]), episode=ep["id"]) for ep in first.values()]
        env.close()
    base, look = results["as flown"], results["look when stuck"]
    diff = np.array([b.rmse - a.rmse for a, b in zip(base, look, strict=True)])
    print(f"{args.planner} at {args.budget_km:g} km, {len(base)} episodes")
    for name, rs in results.items():
        print(
            f"  {name}: RMSE {np.mean([r.rmse for r in rs]):.4f}, stuck {sum(r.stuck for r in rs)}, "
            f"distance {np.mean([r.distance_m for r in rs]):.0f} m"
        )
    print(f"  look when stuck − as flown: {diff.mean():+.4f} ± {ci95(diff):.4f}")


if __name__ == "__main__":
    main()
