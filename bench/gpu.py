"""SynDistNet-R18 on a GPU: training and inference throughput in mixed precision, fast layers under autocast.

Where CUDA is present (on a CPU-only machine it says so and exits 0), in a few minutes:

1. **the fast layers against the unfold ones under autocast** (bfloat16 and float16): local self-attention
   (the exported tiles and the offset loop) and the pixel-adaptive convolution, values and input gradients,
   each against its unfold version run in float32 on the same inputs, as the largest difference relative to
   the largest value;
2. **training images/s** at 512×256: forward + backward + an SGD step of SynDistNet-R18 under bfloat16
   autocast with channels-last tensors, a loss on the distance and the logits (``--batch``, default 8);
3. **inference images/s** at 512×256 in float16 (autocast, ``eval()``, no gradients).

Times use CUDA events after warm-up, medians of ``--repeats`` runs. Run: ``.venv/bin/python bench/gpu.py``.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import torch

from syndist.models.attention import LocalSelfAttention, local_attention_offsets
from syndist.models.pac import PixelAdaptiveConv2d, pixel_adaptive_conv2d_reference
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-12)).item()


def check_layers_under_autocast(device: torch.device) -> None:
    torch.manual_seed(0)
    attention = LocalSelfAttention(64, 64, kernel_size=7, heads=8).to(device)
    pac = PixelAdaptiveConv2d(48, 32, kernel_size=3, init_sigma=2.0).to(device)
    x = torch.randn(2, 64, 32, 64, device=device)
    features, guide = torch.randn(2, 48, 64, 128, device=device), torch.randn(2, 16, 64, 128, device=device)
    cases = {
        "attention, tiles": (lambda t: attention(t), lambda t: attention.forward_unfold(t), x),
        "attention, offsets": (lambda t: local_attention_offsets(*attention._projections(t), attention.heads),
                               lambda t: attention.forward_unfold(t), x),
        "PAC, fast": (lambda t: pac(t, guide), lambda t: pixel_adaptive_conv2d_reference(
            t, guide, pac.weight, pac.bias, pac.sigma), features),
    }
    print("fast layers under autocast against their unfold versions in float32 (max |Δ| / max |reference|):")
    for dtype in (torch.bfloat16, torch.float16):
        for name, (fast, unfold, inputs) in cases.items():
            leaf = inputs.clone().requires_grad_()
            reference = unfold(leaf)
            (grad_reference,) = torch.autograd.grad(reference.square().mean(), leaf)
            with torch.autocast("cuda", dtype=dtype):
                out = fast(leaf)
                (grad,) = torch.autograd.grad(out.float().square().mean(), leaf)
            label = str(dtype).removeprefix("torch.")
            print(f"  {label:9s} {name:20s} output {relative_difference(out, reference):.1e} ({out.dtype}), "
                  f"∂/∂input {relative_difference(grad, grad_reference):.1e}")


def median_ms(function, repeats: int) -> float:
    for _ in range(3):  # warm-up (cuDNN autotuning, allocator)
        function()
    times = []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        function()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def throughput(device: torch.device, batch: int, width: int, height: int, repeats: int) -> None:
    torch.manual_seed(0)
    torch.backends.cudnn.benchmark = True
    net = SynDistNet(SynDistNetConfig()).to(device, memory_format=torch.channels_last)
    image = torch.rand(batch, 3, height, width, device=device).contiguous(memory_format=torch.channels_last)
    labels = torch.randint(0, 10, (batch, height, width), device=device)
    optimizer = torch.optim.SGD(net.parameters(), lr=1e-4)

    def train_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = net(image)
            loss = out["distance"].float().mean() + torch.nn.functional.cross_entropy(out["semantic"].float(), labels)
        loss.backward()
        optimizer.step()

    net.train()
    train = median_ms(train_step, repeats)
    net.eval()

    def infer() -> None:
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16):
            net(image)

    inference = median_ms(infer, repeats)
    print(f"SynDistNet-R18, {width}×{height}, batch {batch}, channels-last:")
    print(f"  training (bf16 autocast, fwd + bwd + SGD step): {train:7.1f} ms/step, "
          f"{batch * 1e3 / train:7.1f} images/s")
    print(f"  inference (fp16 autocast, no_grad):             {inference:7.1f} ms,      "
          f"{batch * 1e3 / inference:7.1f} images/s")
    print(f"  peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("CUDA is not available on this machine: nothing to measure (bench/gpu.py needs a GPU).")
        sys.exit(0)
    device = torch.device("cuda")
    print(f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}")
    check_layers_under_autocast(device)
    throughput(device, args.batch, args.width, args.height, args.repeats)


if __name__ == "__main__":
    main()
