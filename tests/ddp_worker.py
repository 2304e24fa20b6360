"""Run a few training steps and save the parameters (rank 0): the two sides of test_distributed_training.

    python tests/ddp_worker.py OUT.pt OVERRIDE ...                              # one process
    torchrun --standalone --nproc_per_node 2 tests/ddp_worker.py OUT.pt OVERRIDE ...  # two (gloo on CPUs)
"""

import sys

import torch

from syndist.config import load_config
from syndist.train import Trainer


def main() -> None:
    out, overrides = sys.argv[1], sys.argv[2:]
    trainer = Trainer(load_config(None, overrides))
    trainer.fit()
    if trainer.dist.is_main:
        torch.save({k: v.detach().clone() for k, v in trainer.objective.named_parameters()}, out)
    if trainer.dist.enabled:
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
