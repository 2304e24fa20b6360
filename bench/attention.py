"""Local self-attention: the two fast implementations (tiles, offset loop) against the obvious (unfold) one.

Forward + backward on the CPU at batch 4, 128 channels, 32×64 pixels, k = 7, 8 heads. Prints the largest
differences of the outputs and gradients, the median time of interleaved runs (one warm-up first) at each
thread count, **quiet and beside a competing load** (``bench/_load.py``: a 2-thread PyTorch job of this
benchmark's own, stopped at the end), and the peak memory of one step. Run:
``.venv/bin/python bench/attention.py`` (``--load quiet`` or ``--load loaded`` for one of the two).

Peak memory is measured in two independent ways:

* **tensor accounting** (the figure the ratio uses): a ``TorchDispatchMode`` sees every ATen operator
  call of the step, forward and backward, and registers the storage of every tensor an operator returns,
  with its size in bytes; a weak reference on the storage subtracts those bytes when the storage is freed
  (the same mechanism as ``torch.distributed._tools.MemTracker``). The running sum is the memory held by
  tensors made during the step (activations, tensors saved for backward, temporaries, gradients) and its
  maximum the peak. Inputs and parameters that exist before the step are not counted; scratch buffers that
  a kernel allocates and frees internally, never returning them as a tensor, are not seen.
* **process peak RSS**: each implementation runs once in a fresh Python process, which resets the
  kernel's resident-memory high-water mark just before the step and reports it after, minus its resident
  size before. This includes allocator overhead and fragmentation, so it is larger and noisier, but it
  needs no trust in the accounting.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import weakref

import torch
from _load import load_average, quiet_and_loaded
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.weak import WeakIdKeyDictionary

from syndist.models.attention import LocalSelfAttention, local_attention, local_attention_offsets

BATCH, CHANNELS, HEIGHT, WIDTH, KERNEL, HEADS = 4, 128, 32, 64, 7, 8


class PeakTensorMemory(TorchDispatchMode):
    """Peak bytes held by the storages of tensors created by operators while the mode is active."""

    def __init__(self):
        super().__init__()
        self.current = 0
        self.peak = 0
        self._tracked = WeakIdKeyDictionary()
        self._refs = []

    def _free(self, nbytes: int, _ref) -> None:
        self.current -= nbytes

    def _track(self, tensor: torch.Tensor) -> None:
        storage = tensor.untyped_storage()
        if storage in self._tracked:  # a view of a storage already counted
            return
        nbytes = storage.nbytes()
        self._tracked[storage] = nbytes
        self._refs.append(weakref.ref(storage, lambda ref, n=nbytes: self._free(n, ref)))
        self.current += nbytes
        self.peak = max(self.peak, self.current)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for leaf in tree_leaves(out):
            if isinstance(leaf, torch.Tensor):
                self._track(leaf)
        return out


def implementations(layer) -> dict:
    """The three forwards of one layer: the exported tiles, the offset loop (appendix E), unfold."""
    return {"unfold": layer.forward_unfold,
            "tiles": lambda x: local_attention(*layer._projections(x), layer.heads),
            "offsets": lambda x: local_attention_offsets(*layer._projections(x), layer.heads)}


def make_inputs(seed: int = 0):
    torch.manual_seed(seed)
    layer = LocalSelfAttention(CHANNELS, CHANNELS, kernel_size=KERNEL, heads=HEADS)
    x = torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, requires_grad=True)
    upstream = torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH)
    return layer, x, upstream


def step(layer, forward, x, upstream) -> None:
    """One forward + backward; gradients land in ``x.grad`` and the layer's ``.grad``."""
    x.grad = None
    layer.zero_grad(set_to_none=True)
    forward(x).backward(upstream)


def peak_tensor_bytes(layer, forward, x, upstream) -> int:
    step(layer, forward, x, upstream)  # warm-up outside the accounting
    x.grad = None
    layer.zero_grad(set_to_none=True)
    with PeakTensorMemory() as tracker:
        forward(x).backward(upstream)
    return tracker.peak


def rss_child(which: str) -> None:
    """Run one step in this (fresh) process and print its peak RSS increase in bytes, as JSON.

    The peak is the kernel's high-water mark ``VmHWM``, reset just before the step (``5`` into
    ``/proc/self/clear_refs``, Linux ≥ 4.0); the increase is that peak minus the resident size before.
    """
    torch.set_num_threads(2)
    layer, x, upstream = make_inputs()
    forward = implementations(layer)[which]
    with torch.no_grad():  # touch the parameters and the allocator once, outside the measurement
        forward(x[:1, :, :8, :8])
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_bytes("VmRSS")
    step(layer, forward, x, upstream)
    print(json.dumps({"rss_increase": _status_bytes("VmHWM") - before}))


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024  # kB
    raise RuntimeError(f"/proc/self/status has no {field}")


def peak_rss_bytes(which: str) -> int:
    out = subprocess.run([sys.executable, __file__, "--rss-child", which], capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["rss_increase"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per implementation (median)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch CPU thread counts to time with (memory does not depend on them)")
    parser.add_argument("--load", choices=["quiet", "loaded", "both"], default="both",
                        help="time without and/or beside a competing 2-thread job")
    parser.add_argument("--rss-child", choices=["unfold", "tiles", "offsets"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rss_child:
        rss_child(args.rss_child)
        return
    torch.set_num_threads(max(args.threads))
    layer, x, upstream = make_inputs()
    print(f"local self-attention, forward+backward, batch {BATCH}, {CHANNELS} channels, {HEIGHT}×{WIDTH}, "
          f"k={KERNEL}, {HEADS} heads, torch {torch.__version__}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} before the run")

    # Agreement: outputs and every gradient (input and parameters). In float32 the two sum in different
    # orders, so they agree to rounding relative to the size of each quantity (a weight's gradient sums
    # 8192 pixels and is in the hundreds); in float64 they agree absolutely.
    worst_relative, worst_absolute64 = 0.0, 0.0
    for dtype in (torch.float32, torch.float64):
        layer.to(dtype)
        xd = x.detach().to(dtype).requires_grad_()
        results = {}
        for name, forward in implementations(layer).items():
            xd.grad = None
            layer.zero_grad(set_to_none=True)
            out = forward(xd)
            out.backward(upstream.to(dtype))
            results[name] = [out.detach(), xd.grad.clone()] + [p.grad.clone() for p in layer.parameters()]
        names = ["output", "∂/∂x"] + [f"∂/∂{n}" for n, _ in layer.named_parameters()]
        pairs = [(f"{fast} {n}", a, b) for fast in ("tiles", "offsets")
                 for n, a, b in zip(names, results[fast], results["unfold"])]
        for n, a, b in pairs:
            diff, scale = (a - b).abs().max().item(), b.abs().max().item()
            if dtype == torch.float32:
                worst_relative = max(worst_relative, diff / scale)
                print(f"  float32 {n:<24s} max |· − unfold| {diff:.2e}, relative to max |unfold| "
                      f"{scale:8.3g}: {diff / scale:.1e}")
            else:
                worst_absolute64 = max(worst_absolute64, diff)
    layer.float()
    print(f"  agree to 1e-5: float32 relative {worst_relative:.1e} {'✓' if worst_relative <= 1e-5 else '✗'}, "
          f"float64 absolute {worst_absolute64:.1e} {'✓' if worst_absolute64 <= 1e-5 else '✗'}")

    forwards = implementations(layer)
    print(f"{load_average()} before the timing")
    rows = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        steps = {name: (lambda f=f: step(layer, f, x, upstream)) for name, f in forwards.items()}
        rows[threads] = quiet_and_loaded(steps, args.repeats, args.load)
    print(f"{load_average()} after the timing")
    mb = 2**20
    print(f"time, median of {args.repeats} interleaved forward+backward steps; speed-up = unfold / that:")
    for threads, result in rows.items():
        for condition, t in result.items():
            cells = ", ".join(f"{name} {t[name] * 1e3:6.0f} ms" + ("" if name == "unfold" else
                              f" ({t['unfold'] / t[name]:.2f}×)") for name in forwards)
            print(f"  {threads} thread{'s' if threads > 1 else ' '}, {condition:6s}: {cells}")
    print("peak memory of one forward+backward step (tensor accounting; peak RSS increase in a fresh process):")
    memory = {name: (peak_tensor_bytes(layer, f, x, upstream), peak_rss_bytes(name)) for name, f in forwards.items()}
    for name, (tensors, rss) in memory.items():
        print(f"  {name:8s} {tensors / mb:6.0f} MB ({tensors / memory['unfold'][0]:.3f} of unfold); "
              f"RSS {rss / mb:6.0f} MB ({rss / memory['unfold'][1]:.3f})")


if __name__ == "__main__":
    main()
