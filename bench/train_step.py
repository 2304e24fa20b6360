"""Images per second of SynDistNet's full training step, beside the networks' forward + backward alone.

The full step is ``Trainer``'s: SynDistNet on frames t and t−1, the pose network on the ordered pair, view
synthesis both ways, every loss (photometric with the adaptive robust loss, per-pixel minimum, auto-mask,
clipping; smoothness; distance consistency; the semantic loss; uncertainty weighting), backward and the
Ranger update. The *networks alone* are the same SynDistNet and PoseNet forward and backward passes with a
trivial loss: what the step would cost if everything around the networks were free. Their difference, as a
share of the step, is the time spent outside the networks (warps, losses, optimiser); data loading is not
in either (a rendered sample is reused).

Beside them, an estimate of the step's **FLOP limit**: the floating-point operations of one full step,
forward and backward (matrix products and convolutions, counted by ``torch.utils.flop_counter``; the
element-wise work is not counted, so the limit is optimistic), and the rate at which this CPU runs a large
3×3 convolution (forward, 256 → 256 channels at 64×64, batch 4, channels-last, at the benchmark's thread
count): their quotient is the images per second the step would reach if all its arithmetic ran at that
rate and nothing else took time. The last column is the step's share of that limit.

Times are medians of ``--repeats`` interleaved runs after a warm-up (``bench/_timing.py``), at 128×64 and
512×256 by default. With CUDA present, a GPU section times training at 512×256 in bf16 with channels-last,
and inference in fp16.

Run: ``.venv/bin/python bench/train_step.py [--batch 2] [--repeats 5] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from syndist.config import load_config
from syndist.data import collate
from syndist.objective import SynDistObjective
from syndist.pipeline import SyntheticPairs
from syndist.train import build_optimizer


def make_batch(width: int, height: int, batch: int) -> dict:
    """One rendered synthetic sample (frames t−1, t; semantics; odometry), repeated ``batch`` times."""
    item = SyntheticPairs(1, width, height, seed=7, with_next=False)[0]
    return collate([item] * batch)


def step_function(objective, optimizer, batch):
    def step():
        loss, _ = objective(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    return step


def networks_function(objective, batch):
    """SynDistNet on both frames and PoseNet on the pair, forward and backward, trivial losses."""
    frames = torch.cat([batch["image"], batch["image_prev"]])

    def networks():
        out = objective.network(frames)
        axis_angle, translation = objective.pose.motion(batch["image_prev"], batch["image"])
        loss = out["distance"].mean() + axis_angle.sum() + translation.sum()
        if "semantic" in out:
            loss = loss + out["semantic"].square().mean()
        loss.backward()
        objective.zero_grad(set_to_none=True)
    return networks


def step_flops(objective, batch) -> int:
    """Floating-point operations of one full step's forward and backward passes (matrix products and
    convolutions), counted by ``FlopCounterMode`` on one thread (work on helper threads would escape it)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with FlopCounterMode(display=False) as counter:
            loss, _ = objective(batch)
            loss.backward()
    finally:
        torch.set_num_threads(threads)
    objective.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def convolution_rate(repeats: int) -> float:
    """FLOP/s of a large 3×3 convolution's forward pass (256 → 256 channels, 64×64, batch 4, channels-last)."""
    x = torch.randn(4, 256, 64, 64).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(256, 256, 3, 3)
    flops = 2 * 4 * 64 * 64 * 256 * 256 * 9
    F.conv2d(x, weight, padding=1)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        F.conv2d(x, weight, padding=1)
        times.append(time.perf_counter() - start)
    return flops / statistics.median(times)


def cpu_section(sizes, batch: int, repeats: int) -> None:
    rate = convolution_rate(repeats)
    print(f"a large 3×3 convolution runs at {rate / 1e9:.0f} GFLOP/s: the rate of the FLOP limit")
    print(f"{'size':>9s} {'full step':>12s} {'networks':>12s} {'img/s step':>11s} {'img/s nets':>11s} {'outside':>8s} "
          f"{'GFLOP/step':>11s} {'img/s limit':>12s} {'of limit':>9s}")
    for width, height in sizes:
        config = load_config(None, [f"data.width={width}", f"data.height={height}", "model.num_scales=1",
                                    "loss.scale_recovery=rescale", "masking.use_masking=false", "run.device=cpu"])
        torch.manual_seed(0)
        objective = SynDistObjective(config)
        optimizer = build_optimizer(config.optim, objective.parameters())
        data = make_batch(width, height, batch)
        functions = {"step": step_function(objective, optimizer, data), "nets": networks_function(objective, data)}
        for f in functions.values():
            f()  # warm-up
        times = {k: [] for k in functions}
        for _ in range(repeats):  # interleaved: load from other programs hits both alike
            for name, f in functions.items():
                start = time.perf_counter()
                f()
                times[name].append(time.perf_counter() - start)
        step, nets = (statistics.median(times[k]) for k in ("step", "nets"))
        flops = step_flops(objective, data)
        limit = rate * batch / flops  # images/s if every FLOP ran at the convolution's rate
        print(f"{width}×{height:<5d} {step * 1e3:10.0f}ms {nets * 1e3:10.0f}ms {batch / step:11.2f} "
              f"{batch / nets:11.2f} {1 - nets / step:8.0%} {flops / 1e9:11.1f} {limit:12.2f} "
              f"{batch / step / limit:9.0%}")


def cuda_section(batch: int, repeats: int) -> None:
    device = torch.device("cuda")
    config = load_config(None, ["data.width=512", "data.height=256", "model.num_scales=1", "run.device=cuda",
                                "loss.scale_recovery=rescale", "masking.use_masking=false"])
    torch.manual_seed(0)
    objective = SynDistObjective(config).to(device).to(memory_format=torch.channels_last)
    optimizer = build_optimizer(config.optim, objective.parameters())
    data = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in make_batch(512, 256, batch).items()}

    def train_step():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss, _ = objective(data)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    def inference():
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16):
            objective.network(data["image"])

    for name, f, images in (("train bf16", train_step, batch), ("inference fp16", inference, batch)):
        f()
        torch.cuda.synchronize()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            f()
            torch.cuda.synchronize()  # a sync point: the GPU's queue must drain to time it
            times.append(time.perf_counter() - start)
        print(f"GPU 512×256 {name:>15s}: {images / statistics.median(times):8.1f} images/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: PyTorch's)")
    parser.add_argument("--sizes", nargs="+", default=["128x64", "512x256"])
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    print(f"SynDistNet-R18 training step, batch {args.batch}, {torch.get_num_threads()} threads, CPU")
    cpu_section(sizes, args.batch, args.repeats)
    if torch.cuda.is_available():
        cuda_section(max(args.batch, 8), args.repeats)
    else:
        print("(no CUDA device: GPU section skipped)")


if __name__ == "__main__":
    main()
