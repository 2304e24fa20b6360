"""Whether one band of the PAC runs as fast on two Python threads at once as alone: the interpreter lock.

The pixel-adaptive layer (``syndist.models.pac``) shares its bands of rows among Python threads, each
running its PyTorch operators on one intra-op thread (``_share``). A PyTorch call releases the global
interpreter lock (GIL) while its kernel runs, but holds it to parse its arguments, to build the views it is
given and to return; when two threads issue short operators, each may wait for the lock at every call, and
handing the lock over costs a thread wake-up. This script times one band's work of the distance decoder's
finest level (512×256, 16 channels, 3×3 taps) **alone, on two Python threads at once and in two processes
at once**, each on its own data and one intra-op thread:

* ``nine products``: the band's modulated columns, one ``torch.mul`` per tap into strided views, as the
  layer computes them;
* ``one product``: the same numbers in one broadcast ``torch.mul`` over the overlapping windows (one call:
  slower alone, the layer's reason for nine, but it holds the lock once);
* ``1×1 convolution``: the band's matrix product (oneDNN), one call of about the same length.

Each figure is the median time per band (ms); "two threads" is the slower of two Python threads running it
at once, "two processes" the slower of two processes doing the same (each with an interpreter, and so a
lock, of its own), and the ratios are those over the time alone: 1.0× means the second core came for
free. Threads that slow down where processes do not are waiting for the lock, not for the memory system.

Run: ``.venv/bin/python bench/threads.py [--rows 14] [--repeats 200]``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import torch
import torch.nn.functional as F


def band_work(rows: int, width: int = 512, channels: int = 16, k: int = 3) -> dict[str, object]:
    """The three ways of one band's work, on data of their own (seeded)."""
    generator = torch.Generator().manual_seed(rows)
    band = torch.randn(1, rows + k - 1, width + k - 1, channels, generator=generator)
    kernels = torch.rand(1, rows, width, k, k, generator=generator)
    columns = torch.empty(1, rows, width, k, k, channels)
    weight = torch.randn(channels, k * k * channels, 1, 1, generator=generator)
    sb, sh, sw, sc = band.stride()
    windows = band.as_strided((1, rows, width, k, k, channels), (sb, sh, sw, sh, sw, sc))

    def nine_products():
        for ty in range(k):
            for tx in range(k):
                torch.mul(windows[:, :, :, ty, tx], kernels[:, :, :, ty, tx, None], out=columns[:, :, :, ty, tx])

    def one_product():
        torch.mul(windows, kernels[..., None], out=columns)

    image = columns.view(1, rows, width, -1).permute(0, 3, 1, 2)  # channels last

    def convolution():
        F.conv2d(image, weight, dilation=2)  # dilation 2: oneDNN's path for a 1×1 kernel (syndist.models.pac)

    return {"nine products": nine_products, "one product": one_product, "1×1 convolution": convolution}


def per_call(name: str, rows: int, repeats: int) -> float:
    """Median seconds of one call of ``name`` on this thread (one intra-op thread), after a warm-up."""
    torch.set_num_threads(1)
    work = band_work(rows)[name]
    work()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=14, help="rows of the band (the layer's: 14 at 512×256)")
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    threads = torch.get_num_threads()
    print(f"one band of {args.rows} rows × 512 × 16 channels, 3×3 taps, float32, CPU; median of {args.repeats}")
    print(f"{'work':18s} {'alone':>10s} {'two threads':>18s} {'two processes':>18s}")
    task = (args.rows, args.repeats)
    with ThreadPoolExecutor(1) as pool, multiprocessing.get_context("spawn").Pool(2) as processes:
        processes.starmap(per_call, [("1×1 convolution", 1, 1)] * 2)  # started before anything is timed
        for name in band_work(1):
            alone = per_call(name, *task)
            other = pool.submit(per_call, name, *task)
            in_threads = max(per_call(name, *task), other.result())
            in_processes = max(processes.starmap(per_call, [(name, *task)] * 2))
            print(f"{name:18s} {alone * 1e3:7.3f} ms {in_threads * 1e3:7.3f} ms = {in_threads / alone:4.2f}× "
                  f"{in_processes * 1e3:7.3f} ms = {in_processes / alone:4.2f}×")
    torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
