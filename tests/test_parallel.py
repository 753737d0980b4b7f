"""The task runner: results, worker set-up, bad arguments, and workers safe from the parent's threads."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from uram_sim.parallel import run_tasks

# a worker's task that needs OpenMP threads of its own: in a fork of a parent whose GNU libgomp
# has threads, its first parallel region never returns
WORKER_MODULE = """
import torch

def convolve(seed):
    torch.set_num_threads(2)
    generator = torch.Generator().manual_seed(seed)
    x = torch.rand(8, 16, 50, 50, generator=generator)
    conv = torch.nn.Conv2d(16, 16, 3)
    with torch.no_grad():
        for _ in range(5):
            conv(x)
    return seed
"""

PARENT_SCRIPT = """
import torch
from uram_sim.parallel import run_tasks
from threaded_task import convolve

torch.set_num_threads(2)
a = torch.rand(512, 512)
for _ in range(5):
    a @ a  # the parent's OpenMP pool now has its threads
print(sorted(run_tasks(convolve, [(s,) for s in range(4)], workers=2)))
"""


def test_a_local_pool_gives_every_task_s_result() -> None:
    assert sorted(run_tasks(pow, [(2, 3), (3, 2), (2, 5)], workers=2)) == [8, 9, 32]
    assert list(run_tasks(pow, [(2, 3), (3, 2)], workers=1)) == [8, 9]
    assert list(run_tasks(pow, [], workers=2)) == []


def test_the_initializer_runs_in_each_worker_before_its_tasks() -> None:
    # os.getpid as the task: each worker's id, and none of them this process's
    pids = set(run_tasks(os.getpid, [()] * 6, workers=2, initializer=os.getpid))
    assert 1 <= len(pids) <= 2 and os.getpid() not in pids


@pytest.mark.parametrize(("kwargs", "message"), [({"executor": "dask"}, "executor"), ({"workers": 0}, "workers")])
def test_bad_arguments_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        list(run_tasks(pow, [(2, 3)], **kwargs))


def test_workers_run_threaded_torch_after_the_parent_did(tmp_path: Path) -> None:
    (tmp_path / "threaded_task.py").write_text(textwrap.dedent(WORKER_MODULE))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    try:
        done = subprocess.run(
            [sys.executable, "-c", PARENT_SCRIPT], env=env, capture_output=True, text=True, timeout=120
        )
    except subprocess.TimeoutExpired:
        pytest.fail("the workers hung: they inherited the parent's OpenMP threads")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[0, 1, 2, 3]"


USER_SCRIPT = """
from uram_sim.parallel import run_tasks
from uram_sim.recon import register_reconstructor
from uram_sim.recon.registry import available_reconstructors


@register_reconstructor("users_own")
class UsersOwn:
    def reconstruct(self, observation): ...


if __name__ == "__main__":
    print(all("users_own" in names for names in run_tasks(available_reconstructors, [()] * 2, workers=2)))
"""


def test_workers_see_what_the_caller_s_script_registers_at_module_level(tmp_path: Path) -> None:
    script = tmp_path / "user_script.py"
    script.write_text(textwrap.dedent(USER_SCRIPT))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True"
