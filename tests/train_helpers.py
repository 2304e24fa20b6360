"""Shared by the training tests: a tiny synthetic WoodScape-layout dataset, rendered once per test process."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

TINY = ["data.width=64", "data.height=32", "data.batch_size=2", "data.cameras=[FV]",
        "model.use_attention=false", "model.use_semantic_head=false", "model.use_semantic_guidance=false",
        "masking.use_masking=false", "loss.scale_recovery=rescale", "run.device=cpu", "run.threads=1",
        "data.workers=0", "run.log_every=1", "init_distance=2.0"]
"""Overrides of a distance-only network on 64×32 images: a step in a fraction of a second."""


_SCRATCH: list[tempfile.TemporaryDirectory] = []
"""The tiny dataset's folder, alive as long as the test process."""


@functools.lru_cache(maxsize=1)
def tiny_dataset() -> Path:
    """3 drives × 8 frames of the FV camera at 96×72 (train, val and test: 8 samples each)."""
    from syndist.writers import GenerateConfig, generate_dataset

    scratch = tempfile.TemporaryDirectory(prefix="syndist_tiny_")  # removed when the process exits
    _SCRATCH.append(scratch)
    root = Path(scratch.name) / "data"
    generate_dataset(GenerateConfig(out=root, sequences=3, frames=8, width=96, height=72, cameras=("FV",),
                                    supersample=1))
    return root


def tiny_overrides(out: Path, *extra: str) -> list[str]:
    return [*TINY, f"data.root={tiny_dataset()}", f"run.out={out}", *extra]


@functools.lru_cache(maxsize=1)
def tiny_weights() -> tuple[dict, dict]:
    """An untrained network of TINY's configuration: (the configuration as a checkpoint stores it, the weights as
    the objective's state dict holds them, under "network."). Seeded; built once per test process."""
    import torch

    from syndist.config import config_to_dict, load_config
    from syndist.models.syndistnet import SynDistNet

    config = load_config(None, [*TINY, "run.out=unused"])
    torch.manual_seed(0)
    model = SynDistNet(config.model)
    return config_to_dict(config), {f"network.{k}": v for k, v in model.state_dict().items()}


def tiny_checkpoint(path: Path) -> Path:
    """A checkpoint that predict and evaluate load (``syndist.checkpoint.load_model``), written without training."""
    from syndist.checkpoint import save_checkpoint

    config, weights = tiny_weights()
    return save_checkpoint(path, {"config": config, "objective": weights})
