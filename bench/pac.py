"""Pixel-adaptive convolution: the fast layer against the unfold reference, forward + backward, on the CPU.

Size: batch 4, 64 → 64 channels, 64×128 pixels, k = 3, 32 guidance channels, float32.

Time: median of ``--repeats`` interleaved forward + backward steps after a warm-up step (gradients of x,
guide, weight, bias and σ all computed), at each thread count of ``--threads`` (default: 1, then PyTorch's
default), **quiet and beside a competing load** (``bench/_load.py``: a 2-thread PyTorch job of this
benchmark's own, stopped at the end; ``--load quiet`` or ``--load loaded`` for one of the two). Beside such a
job each parallel operator waits about one scheduler time slice for its second thread, so the figures
depend on the number of operators more than on their size (appendix E).

Memory, two ways:

* **peak allocated** — the peak, during one forward + backward step, of the bytes held by PyTorch's CPU
  allocator, above what it held before the step (inputs and weights are excluded; everything the step
  allocates, including what autograd saves and the gradients, is counted). Read from the ``[memory]``
  events that ``torch.profiler`` records with ``profile_memory=True``: each carries the allocator's running
  total ("Total Allocated"), and we take its maximum minus the total before the first event;
* **peak RSS growth** — a cross-check outside PyTorch: a fresh Python process per variant builds the
  inputs, reads its peak resident set size (``VmHWM`` in ``/proc/self/status``; not ``ru_maxrss``, which
  Linux carries over from the parent process across ``exec``), runs one step and reads it again. It
  includes the allocator's and the OS's slack, so it is coarser.

The variants' timed steps alternate (unfold, fast, unfold, …) so that a change of load hits both alike.

Run: ``.venv/bin/python bench/pac.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import torch
from _load import load_average, quiet_and_loaded
from torch.profiler import ProfilerActivity, profile

from syndist.models.pac import pixel_adaptive_conv2d, pixel_adaptive_conv2d_reference

VARIANTS = {"unfold": pixel_adaptive_conv2d_reference, "fast": pixel_adaptive_conv2d}
BATCH, CHANNELS, HEIGHT, WIDTH, KERNEL, GUIDE_CHANNELS = 4, 64, 64, 128, 3, 32


def make_inputs(seed: int = 0) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Leaves of one PAC call (all requiring gradients) and the upstream gradient ∂L/∂x'."""
    generator = torch.Generator().manual_seed(seed)
    leaves = {
        "x": torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=generator),
        "guide": torch.randn(BATCH, GUIDE_CHANNELS, HEIGHT, WIDTH, generator=generator),
        "weight": torch.randn(CHANNELS, CHANNELS, KERNEL, KERNEL, generator=generator) * 0.05,
        "bias": torch.zeros(CHANNELS),
        "sigma": torch.tensor(4.0),
    }
    upstream = torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=generator)
    return {key: value.requires_grad_() for key, value in leaves.items()}, upstream


def step(function, leaves: dict[str, torch.Tensor], upstream: torch.Tensor) -> None:
    """One forward + backward pass; the gradients are dropped afterwards."""
    function(**leaves).backward(upstream)
    for leaf in leaves.values():
        leaf.grad = None


def peak_allocated_bytes(function, leaves, upstream) -> int:
    """Peak bytes held by PyTorch's CPU allocator during one step, above the total before it."""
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


def rss_growth_bytes(variant: str) -> int:
    """Growth of the peak resident set size of a fresh process during one step of ``variant``."""
    result = subprocess.run(
        [sys.executable, __file__, "--rss-child", variant], capture_output=True, text=True, check=True
    )
    return int(result.stdout.strip().splitlines()[-1])


def peak_rss_bytes() -> int:
    """This process's peak resident set size (``VmHWM``), in bytes (Linux)."""
    with open("/proc/self/status") as file:
        line = next(line for line in file if line.startswith("VmHWM:"))
    return int(line.split()[1]) * 1024  # reported in kB


def rss_child(variant: str) -> None:
    torch.manual_seed(0)
    leaves, upstream = make_inputs()
    before = peak_rss_bytes()
    step(VARIANTS[variant], leaves, upstream)
    print(peak_rss_bytes() - before)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", default="1,0",
                        help="comma-separated torch thread counts to time at (0: PyTorch's default)")
    parser.add_argument("--load", choices=["quiet", "loaded", "both"], default="both",
                        help="time without and/or beside a competing 2-thread job")
    parser.add_argument("--rss-child", choices=sorted(VARIANTS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rss_child:
        rss_child(args.rss_child)
        return
    default_threads = torch.get_num_threads()
    torch.manual_seed(0)
    leaves, upstream = make_inputs()
    with torch.no_grad():  # the two must agree before their costs are compared
        difference = (pixel_adaptive_conv2d(**leaves) - pixel_adaptive_conv2d_reference(**leaves)).abs().max()
    print(f"PAC forward + backward, batch {BATCH}, {CHANNELS}→{CHANNELS} ch, {HEIGHT}×{WIDTH}, k = {KERNEL}, "
          f"{GUIDE_CHANNELS} guidance ch, float32; max |fast − unfold| = {difference:.1e}")
    memory = {name: (peak_allocated_bytes(function, leaves, upstream), rss_growth_bytes(name))
              for name, function in VARIANTS.items()}
    mib = 2**20
    print(f"{'':8s} {'peak allocated':>15s} {'peak RSS growth':>16s}")
    for name, (allocated, rss) in memory.items():
        print(f"{name:8s} {allocated / mib:11.1f} MiB {rss / mib:12.1f} MiB")
    (a_u, r_u), (a_f, r_f) = memory["unfold"], memory["fast"]
    print(f"{'ratio':8s} {a_u / a_f:11.2f} ×   {r_u / max(r_f, 1):12.2f} ×   (unfold / fast)")
    print(f"{load_average()} before the timing")
    for threads in (int(t) or default_threads for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        steps = {name: (lambda f=f: step(f, leaves, upstream)) for name, f in VARIANTS.items()}
        for condition, seconds in quiet_and_loaded(steps, args.repeats, args.load).items():
            print(f"{threads} thread{'s' if threads > 1 else ' '}, {condition:6s}: median of {args.repeats}: "
                  f"unfold {seconds['unfold'] * 1e3:7.1f} ms, fast {seconds['fast'] * 1e3:7.1f} ms, "
                  f"unfold / fast = {seconds['unfold'] / seconds['fast']:.2f} ×")
    print(f"{load_average()} after the timing")
    torch.set_num_threads(default_threads)

if __name__ == "__main__":
    main()
