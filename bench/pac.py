"""Pixel-adaptive convolution on the CPU: the layer against a 3×3 convolution and its two references, and
SynDistNet's distance decoder with and without guidance, forward + backward.

**Layer.** Batch 4, 64 → 64 channels, 64×128 pixels, k = 3, 32 guidance channels, float32. Variants:
``conv`` (``F.conv2d``: the cost a PAC layer is measured against), ``unfold``
(``pixel_adaptive_conv2d_reference``), ``offsets`` (``pixel_adaptive_conv2d_offsets``, the offset loop) and
``pointwise`` (``pixel_adaptive_conv2d``, the layer's: every matrix product a 1×1 convolution), each
channels-last (``--contiguous`` for the default memory format), gradients of x, guide, weight, bias and σ.

**Decoder** (``--no-decoder`` to skip). SynDistNet-R18's distance decoder at 512×256, batch 1 (``--width``,
``--height``): plain (3×3 fusing convolutions) and guided (PAC layers guided by features of the semantic
decoder's widths), the encoder's features and the guidance as leaves that require gradients, as
``bench/network.py --parts`` times it; the last line gives guided ÷ plain.

**Levels** (``--levels``). The decoder's five fusing layers one by one, at their own shapes (level ``l``:
``c_l + c_enc(l−1)`` → ``c_l`` channels at ``W/2^l × H/2^l``, batch 1, a guide of ``c_l`` channels): the
3×3 convolution and the PAC layer, forward alone (no gradients) and forward + backward (all five
gradients). On one thread, quiet, also the time the PAC layer spends inside its own 1×1 convolutions (three
passes' worth where it keeps the products, four elsewhere), read from ``torch.profiler``
(``convolution_milliseconds``, three steps; on several threads the profiler adds up the threads' CPU
times, which is not a share of the wall-clock time, so it is left out there), and what is left, PAC − its
1×1 convolutions: the kernels, the element-wise passes over ``k²`` numbers per pixel, the guide's
gradient and the Python around them.

Time: median of ``--repeats`` forward + backward steps after a warm-up step, the variants' steps
interleaved (conv, unfold, offsets, pointwise, conv, …) so that a change of load hits all alike, at each
thread count of ``--threads`` (default: 1, then PyTorch's default), **quiet and beside a competing load**
(``bench/_load.py``: a 2-thread PyTorch job of this benchmark's own, stopped at the end; ``--load quiet``
or ``--load loaded`` for one of the two). Beside such a job each parallel operator waits about one
scheduler time slice for its second thread, so the figures depend on the number of operators more than on
their size (appendix E).

Memory of the layer variants, two ways:

* **peak allocated** — the peak, during one forward + backward step, of the bytes held by PyTorch's CPU
  allocator, above what it held before the step (inputs and weights are excluded; everything the step
  allocates, including what autograd saves and the gradients, is counted). Read from the ``[memory]``
  events that ``torch.profiler`` records with ``profile_memory=True``: each carries the allocator's running
  total ("Total Allocated"), and we take its maximum minus the total before the first event. The pointwise
  layer keeps a few temporaries of at most 16 MiB each from call to call; they are allocated before the
  measured step (by the warm-up), so they are not counted;
* **peak RSS growth** — a cross-check outside PyTorch: a fresh Python process per variant builds the
  inputs, reads its peak resident set size (``VmHWM`` in ``/proc/self/status``; not ``ru_maxrss``, which
  Linux carries over from the parent process across ``exec``), runs one step and reads it again. It
  includes the allocator's and the OS's slack, and the pointwise layer's kept temporaries, so it is coarser.

Run: ``.venv/bin/python bench/pac.py`` (``--threads 1 --load quiet`` for a short run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import torch
import torch.nn.functional as F
from _load import load_average, quiet_and_loaded
from torch.profiler import ProfilerActivity, profile

from syndist.models.decoders import DECODER_CHANNELS, DistanceDecoder
from syndist.models.pac import (
    pixel_adaptive_conv2d,
    pixel_adaptive_conv2d_offsets,
    pixel_adaptive_conv2d_reference,
)
from syndist.models.resnet import ResNetEncoder


def conv(x, guide, weight, bias, sigma):
    """The 3×3 convolution a PAC layer generalises (the guide and σ are ignored)."""
    return F.conv2d(x, weight, bias, padding=weight.shape[-1] // 2)


VARIANTS = {"conv": conv, "unfold": pixel_adaptive_conv2d_reference, "offsets": pixel_adaptive_conv2d_offsets,
            "pointwise": pixel_adaptive_conv2d}
PACS = ("unfold", "offsets", "pointwise")
BATCH, CHANNELS, HEIGHT, WIDTH, KERNEL, GUIDE_CHANNELS = 4, 64, 64, 128, 3, 32


def make_inputs(seed: int = 0, channels_last: bool = True) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Leaves of one PAC call (all requiring gradients) and the upstream gradient ∂L/∂x'."""
    generator = torch.Generator().manual_seed(seed)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    leaves = {
        "x": torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=generator).contiguous(memory_format=fmt),
        "guide": torch.randn(BATCH, GUIDE_CHANNELS, HEIGHT, WIDTH, generator=generator),
        "weight": torch.randn(CHANNELS, CHANNELS, KERNEL, KERNEL, generator=generator) * 0.05,
        "bias": torch.zeros(CHANNELS),
        "sigma": torch.tensor(4.0),
    }
    upstream = torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=generator).contiguous(memory_format=fmt)
    return {key: value.requires_grad_() for key, value in leaves.items()}, upstream


def step(function, leaves: dict[str, torch.Tensor], upstream: torch.Tensor) -> None:
    """One forward + backward pass; the gradients are dropped afterwards."""
    function(**leaves).backward(upstream)
    for leaf in leaves.values():
        leaf.grad = None


def peak_allocated_bytes(function, leaves, upstream) -> int:
    """Peak bytes held by PyTorch's CPU allocator during one step, above the total before it."""
    step(function, leaves, upstream)  # warm-up: buffers kept from call to call are made here
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as profiler:
        step(function, leaves, upstream)
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "trace.json")
        profiler.export_chrome_trace(path)
        with open(path) as file:
            events = [e for e in json.load(file)["traceEvents"] if e.get("name") == "[memory]"]
    events = [e["args"] for e in events if e["args"].get("Device Type", 0) == 0]  # CPU allocations only
    before = events[0]["Total Allocated"] - events[0]["Bytes"]
    return max(e["Total Allocated"] for e in events) - before


def rss_growth_bytes(variant: str, channels_last: bool) -> int:
    """Growth of the peak resident set size of a fresh process during one step of ``variant``."""
    command = [sys.executable, __file__, "--rss-child", variant] + ([] if channels_last else ["--contiguous"])
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    return int(result.stdout.strip().splitlines()[-1])


def peak_rss_bytes() -> int:
    """This process's peak resident set size (``VmHWM``), in bytes (Linux)."""
    with open("/proc/self/status") as file:
        line = next(line for line in file if line.startswith("VmHWM:"))
    return int(line.split()[1]) * 1024  # reported in kB


def rss_child(variant: str, channels_last: bool) -> None:
    torch.manual_seed(0)
    leaves, upstream = make_inputs(channels_last=channels_last)
    before = peak_rss_bytes()
    step(VARIANTS[variant], leaves, upstream)
    print(peak_rss_bytes() - before)


def decoder_steps(width: int, height: int) -> dict[str, object]:
    """Forward + backward of SynDistNet-R18's distance decoder, plain and guided, on leaves."""
    generator = torch.Generator().manual_seed(0)
    channels = ResNetEncoder(18).channels
    features = [torch.randn(1, c, height // 2 ** (l + 1), width // 2 ** (l + 1), generator=generator).requires_grad_()
                for l, c in enumerate(channels)]
    guidance = [torch.randn(1, c, height // 2**l, width // 2**l, generator=generator).requires_grad_()
                for l, c in enumerate(DECODER_CHANNELS)]
    decoders = {"plain": DistanceDecoder(channels),
                "guided": DistanceDecoder(channels, guidance_channels=DECODER_CHANNELS)}

    def run(name):
        decoders[name].zero_grad(set_to_none=True)
        decoders[name](features, guidance if name == "guided" else None)[0].mean().backward()
        for leaf in (*features, *guidance):
            leaf.grad = None

    return {name: (lambda name=name: run(name)) for name in decoders}


def level_inputs(width: int, height: int, level: int) -> dict[str, torch.Tensor]:
    """Leaves of the guided distance decoder's fusing layer at ``level`` (SynDistNet-R18), and the upstream."""
    generator = torch.Generator().manual_seed(level)
    encoder = ResNetEncoder(18).channels
    C = DECODER_CHANNELS[level] + (encoder[level - 1] if level > 0 else 0)
    O = D = DECODER_CHANNELS[level]
    H, W = height // 2**level, width // 2**level
    last = torch.channels_last
    return {"x": torch.randn(1, C, H, W, generator=generator).contiguous(memory_format=last).requires_grad_(),
            "guide": torch.randn(1, D, H, W, generator=generator).requires_grad_(),
            "weight": (torch.randn(O, C, KERNEL, KERNEL, generator=generator) * 0.05).requires_grad_(),
            "bias": torch.zeros(O, requires_grad=True),
            "sigma": torch.tensor(4.0, requires_grad=True),
            "upstream": torch.randn(1, O, H, W, generator=generator).contiguous(memory_format=last)}


def convolution_milliseconds(function, leaves: dict[str, torch.Tensor], upstream: torch.Tensor,
                             steps: int = 3) -> float:
    """Milliseconds per forward + backward step spent in ``function``'s convolutions (the PAC layer's 1×1
    convolutions run as ``aten::mkldnn_convolution`` and ``aten::convolution_backward``), from
    ``torch.profiler``'s self CPU time over ``steps`` steps (a wall-clock share on one thread only)."""
    step(function, leaves, upstream)
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        for _ in range(steps):
            step(function, leaves, upstream)
    names = ("aten::mkldnn_convolution", "aten::convolution_backward")
    total_us = sum(event.self_cpu_time_total for event in profiler.key_averages() if event.key in names)
    return total_us / 1e3 / steps


def print_levels(width: int, height: int, repeats: int, mode: str, threads: int) -> None:
    """Per fusing layer of the guided decoder: conv and PAC, forward and forward + backward; on one thread,
    quiet, also the PAC's time inside its 1×1 convolutions and the rest."""
    split = threads == 1 and mode != "loaded"
    totals: dict[tuple[str, str], float] = {}
    inside_total = 0.0
    label = f"{threads} thread{'s' if threads > 1 else ' '}"
    for level in range(5):
        leaves = level_inputs(width, height, level)
        upstream = leaves.pop("upstream")
        inside = convolution_milliseconds(pixel_adaptive_conv2d, leaves, upstream) if split else 0.0
        inside_total += inside

        def forward(function, leaves=leaves):
            with torch.no_grad():
                function(**leaves)

        steps = {"conv": lambda leaves=leaves, u=upstream: step(conv, leaves, u),
                 "pac": lambda leaves=leaves, u=upstream: step(pixel_adaptive_conv2d, leaves, u),
                 "conv forward": lambda: forward(conv), "pac forward": lambda: forward(pixel_adaptive_conv2d)}
        for condition, seconds in quiet_and_loaded(steps, repeats, mode).items():
            ms = {name: value * 1e3 for name, value in seconds.items()}
            for name, value in ms.items():
                totals[(condition, name)] = totals.get((condition, name), 0.0) + value
            C, O, H, W = leaves["x"].shape[1], leaves["weight"].shape[0], *leaves["x"].shape[2:]
            rest = (f", of which its 1×1 convolutions {inside:5.1f} ms ({inside / ms['conv']:4.2f}× conv) and the "
                    f"rest {ms['pac'] - inside:5.1f} ms") if split and condition == "quiet" else ""
            print(f"level {level} ({C:3d}→{O:3d} ch, {W:3d}×{H:3d}), {label}, {condition:6s}: "
                  f"forward conv {ms['conv forward']:5.1f} ms, PAC {ms['pac forward']:5.1f} ms "
                  f"= {ms['pac forward'] / ms['conv forward']:4.2f}×; forward + backward conv {ms['conv']:5.1f} ms, "
                  f"PAC {ms['pac']:5.1f} ms = {ms['pac'] / ms['conv']:4.2f}×{rest}")
    for condition in sorted({c for c, _ in totals}, reverse=True):
        conv_ms, pac_ms = totals[(condition, "conv")], totals[(condition, "pac")]
        rest = (f"; its 1×1 convolutions {inside_total:6.1f} ms = {inside_total / conv_ms:4.2f}× conv, the rest "
                f"{pac_ms - inside_total:6.1f} ms") if split and condition == "quiet" else ""
        print(f"all five levels, {label}, {condition:6s}: forward + backward conv {conv_ms:6.1f} ms, PAC "
              f"{pac_ms:6.1f} ms = {pac_ms / conv_ms:4.2f}×{rest}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", default="1,0",
                        help="comma-separated torch thread counts to time at (0: PyTorch's default)")
    parser.add_argument("--load", choices=["quiet", "loaded", "both"], default="both",
                        help="time without and/or beside a competing 2-thread job")
    parser.add_argument("--contiguous", action="store_true", help="the layer's x in the default memory format")
    parser.add_argument("--no-decoder", action="store_true", help="time the layer only")
    parser.add_argument("--levels", action="store_true",
                        help="only the decoder's five PAC layers one by one against their 3×3 convolutions")
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--rss-child", choices=sorted(VARIANTS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    channels_last = not args.contiguous
    if args.rss_child:
        rss_child(args.rss_child, channels_last)
        return
    default_threads = torch.get_num_threads()
    if args.levels:
        print(f"{load_average()} before the timing")
        for threads in (int(t) or default_threads for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            print_levels(args.width, args.height, args.repeats, args.load, threads)
        print(f"{load_average()} after the timing")
        torch.set_num_threads(default_threads)
        return
    torch.manual_seed(0)
    leaves, upstream = make_inputs(channels_last=channels_last)
    with torch.no_grad():  # the PACs must agree before their costs are compared
        reference = pixel_adaptive_conv2d_reference(**leaves)
        difference = max(float((VARIANTS[name](**leaves) - reference).abs().max()) for name in ("offsets", "pointwise"))
    print(f"PAC forward + backward, batch {BATCH}, {CHANNELS}→{CHANNELS} ch, {HEIGHT}×{WIDTH}, k = {KERNEL}, "
          f"{GUIDE_CHANNELS} guidance ch, float32, x {'channels-last' if channels_last else 'contiguous'}; "
          f"max |fast − unfold| = {difference:.1e}")
    memory = {name: (peak_allocated_bytes(VARIANTS[name], leaves, upstream), rss_growth_bytes(name, channels_last))
              for name in PACS}
    mib = 2**20
    print(f"{'':10s} {'peak allocated':>15s} {'peak RSS growth':>16s}")
    for name, (allocated, rss) in memory.items():
        print(f"{name:10s} {allocated / mib:11.1f} MiB {rss / mib:12.1f} MiB")
    print(f"{load_average()} before the timing")
    decoders = None if args.no_decoder else decoder_steps(args.width, args.height)
    for threads in (int(t) or default_threads for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        steps = {name: (lambda f=f: step(f, leaves, upstream)) for name, f in VARIANTS.items()}
        for condition, seconds in quiet_and_loaded(steps, args.repeats, args.load).items():
            ratios = ", ".join(f"{name} {seconds[name] * 1e3:6.1f} ms = {seconds[name] / seconds['conv']:4.2f}×"
                               for name in VARIANTS)
            print(f"layer, {threads} thread{'s' if threads > 1 else ' '}, {condition:6s}: median of {args.repeats}: "
                  f"{ratios} (÷ conv); unfold ÷ pointwise = {seconds['unfold'] / seconds['pointwise']:.2f}×")
        if decoders is not None:
            for condition, seconds in quiet_and_loaded(decoders, args.repeats, args.load).items():
                plain, guided = seconds["plain"], seconds["guided"]
                print(f"distance decoder, {args.width}×{args.height}, {threads} thread{'s' if threads > 1 else ' '}, "
                      f"{condition:6s}: median of {args.repeats}: plain {plain * 1e3:6.1f} ms, guided "
                      f"{guided * 1e3:6.1f} ms, guided ÷ plain = {guided / plain:.2f}×")
    print(f"{load_average()} after the timing")
    torch.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
