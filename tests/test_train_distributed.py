"""torchrun with two CPU processes (gloo) against one process with the doubled batch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.train_helpers import tiny_overrides

WORKER = Path(__file__).with_name("ddp_worker.py")


def _run(command: list[str], cwd: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]


@pytest.mark.slow
def test_two_processes_equal_one_with_the_doubled_batch(tmp_path):
    # Global batch 4 either way: two processes of 2, or one process accumulating two micro-batches of 2.
    common = ["data.batch_size=4", "schedule.max_steps=2", "run.checkpoint_every=1000"]
    single, double = tmp_path / "one.pt", tmp_path / "two.pt"
    _run([sys.executable, str(WORKER), str(single),
          *tiny_overrides(tmp_path / "one", *common, "data.micro_batch_size=2")], tmp_path)
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER),
          str(double), *tiny_overrides(tmp_path / "two", *common)], tmp_path)
    a, b = torch.load(single, weights_only=True), torch.load(double, weights_only=True)
    assert a.keys() == b.keys()
    initial_moved = 0
    for key in a:
        torch.testing.assert_close(b[key], a[key], atol=1e-5, rtol=1e-5, msg=key)
    # and the parameters did move (two updates, not two copies of the initial weights)
    from syndist.config import load_config
    from syndist.objective import SynDistObjective

    torch.manual_seed(0)
    fresh = dict(SynDistObjective(load_config(None, tiny_overrides(tmp_path / "x"))).named_parameters())
    initial_moved = sum(not torch.equal(fresh[k].detach(), a[k]) for k in a)
    assert initial_moved > len(a) // 2
