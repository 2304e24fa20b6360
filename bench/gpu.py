"""SynDistNet on a GPU: training and inference images/s, data loading, peak memory, host synchronisations.

One prepared script. Where CUDA is present it measures, in a few minutes, at 512×256 (``--width``,
``--height``) with a batch of ``--batch`` images:

1. **synchronisations**: one training step that is not a log step, then one that is, under
   ``torch.cuda.set_sync_debug_mode("warn")``: every operation that made the host wait for the GPU, by the
   line that asked for it (none expected in the first, the read of the log's numbers in the second);
2. **training** images/s and peak memory of the real step (``Trainer.train_step``: SynDistNet-R18 with
   attention, both heads and semantic guidance, the pose network, every loss, Ranger), for fp32 and bf16
   autocast, each with and without channels-last (``run.precision``, ``run.channels_last``);
3. **inference** images/s and peak memory of the same network (``eval()``, no gradients), the same variants;
4. **data loading** images/s of the trainer's DataLoader (its workers, pinned memory) against the step's;
5. the **fast layers** against their unfold versions under autocast (bfloat16 and float16): local
   self-attention and the pixel-adaptive convolution, values and input gradients, as the largest
   difference relative to the largest value of the float32 unfold version.

Each time is the median of ``--repeats`` runs after ``--warmup`` untimed ones, on the GPU's clock (CUDA
events) and on the host's (a run of the repeats back to back, synchronised once at the end: what a
pipelined run gets); every variant's speed is also given as a ratio to fp32 without channels-last, measured
in the same run. Peak memory is ``torch.cuda.max_memory_allocated`` since the variant started.

Without CUDA it says so and exits 0. ``--device cpu`` runs every section once on the CPU (no timing worth
reading), to check the script: ``.venv/bin/python bench/gpu.py --device cpu --width 64 --height 32
--batch 2 --repeats 1 --warmup 1 --loader-batches 1``.

Run: ``.venv/bin/python bench/gpu.py [--batch 8] [--repeats 10] [--data FOLDER]`` (``--data``: a WoodScape-layout
folder, ``syndist generate``'s; by default synthetic frames are rendered on the fly, as ``data.source=synthetic``
trains).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

from syndist.config import load_config
from syndist.train import Trainer

VARIANTS = {"fp32": ("fp32", False), "fp32 + channels-last": ("fp32", True),
            "bf16": ("bf16", False), "bf16 + channels-last": ("bf16", True)}
"""The training and inference variants: (``run.precision``, ``run.channels_last``)."""


def settings(args, out: Path, precision: str = "fp32", channels_last: bool = False) -> list[str]:
    """The ``--set`` overrides of a run of the paper's configuration at the benchmark's size."""
    pairs = args.batch * (args.loader_batches + 2)  # enough for the loading section's batches
    data = ["data.source=woodscape", f"data.root={args.data}"] if args.data else \
        [f"data.synthetic_pairs={pairs}", "data.synthetic_val_pairs=1"]
    return [f"data.width={args.width}", f"data.height={args.height}", f"data.batch_size={args.batch}",
            f"run.device={args.device}", f"run.precision={precision}",
            f"run.channels_last={str(channels_last).lower()}", f"run.out={out}", "run.log_every=1000000", *data]


def synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timings(function, device: torch.device, repeats: int, warmup: int) -> tuple[float, float]:
    """(median ms per call on the device's clock, mean ms per call on the host's clock, back to back)."""
    for _ in range(warmup):
        function()
    synchronise(device)
    events = []
    start = time.perf_counter()
    for _ in range(repeats):
        if device.type == "cuda":
            begin, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            begin.record()
            function()
            end.record()
            events.append((begin, end))
        else:
            function()
    synchronise(device)
    host = (time.perf_counter() - start) * 1e3 / repeats
    device_ms = statistics.median(b.elapsed_time(e) for b, e in events) if events else host
    return device_ms, host


@contextlib.contextmanager
def peak_memory(device: torch.device, into: dict):
    """Put the peak of allocated device memory while the block runs in ``into["peak"]`` (text, GiB)."""
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    try:
        yield
    finally:
        into["peak"] = f"{torch.cuda.max_memory_allocated(device) / 2**30:6.2f} GiB" if device.type == "cuda" else "n/a"


def first_batch(trainer: Trainer) -> list[dict]:
    """The first update's micro-batches of ``trainer``'s loader (rendered or read once, reused by every variant)."""
    return next(trainer.batches())


def synchronisations(args, device: torch.device, batches: list[dict]) -> None:
    """Section 1: the operations that made the host wait, in a step without and with the log's read."""
    if device.type != "cuda":
        print("1. synchronisations: CUDA's sync debug mode needs a GPU (skipped)")
        return
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(load_config(None, settings(args, Path(out))))
        for _ in range(args.warmup):
            trainer.train_step(batches, read=False)
        trainer.read_back()
        synchronise(device)
        print("1. synchronisations (torch.cuda.set_sync_debug_mode('warn')), by the line that asked:")
        for read in (False, True):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                torch.cuda.set_sync_debug_mode("warn")
                try:
                    trainer.train_step(batches, read=read)
                finally:
                    torch.cuda.set_sync_debug_mode("default")
            where = collections.Counter(f"{Path(w.filename).name}:{w.lineno}" for w in caught
                                        if "synchroniz" in str(w.message).lower())
            label = "a log step (read=True)" if read else "a step that is not a log step"
            lines = "".join(f"\n     {n} × {line}" for line, n in where.most_common(8))
            print(f"   {label}: {sum(where.values())}{lines}")


def training(args, device: torch.device, batches: list[dict]) -> dict[str, float]:
    """Section 2: images/s and peak memory of the training step for each variant. Returns images/s."""
    print(f"2. training step, {args.width}×{args.height}, batch {args.batch} (Trainer.train_step, Ranger):")
    rates = {}
    for name, (precision, channels_last) in VARIANTS.items():
        with tempfile.TemporaryDirectory() as out:
            trainer = Trainer(load_config(None, settings(args, Path(out), precision, channels_last)))
            memory = {}
            try:
                with peak_memory(device, memory):
                    gpu, host = timings(lambda t=trainer: t.train_step(batches, read=False), device, args.repeats,
                                        args.warmup)
                    loss = trainer.read_back()[-1]["loss"]
            except torch.cuda.OutOfMemoryError:
                print(f"   {name:22s} out of memory (try --batch {max(1, args.batch // 2)})")
                continue
            rates[name] = args.batch * 1e3 / host
            ratio = rates[name] / rates.get("fp32", rates[name])
            print(f"   {name:22s} {gpu:8.1f} ms/step (device) {host:8.1f} ms/step (host) {rates[name]:8.1f} "
                  f"images/s {ratio:5.2f}× fp32  peak {memory['peak']}  loss {loss:.4f}")
            del trainer
    return rates


def inference(args, device: torch.device, batches: list[dict]) -> None:
    """Section 3: images/s and peak memory of the network alone, in eval mode, without gradients."""
    print(f"3. inference, {args.width}×{args.height}, batch {args.batch} (SynDistNet.eval(), no_grad):")
    baseline = None
    image = batches[0]["image"].to(device)
    for name, (precision, channels_last) in VARIANTS.items():
        with tempfile.TemporaryDirectory() as out:
            trainer = Trainer(load_config(None, settings(args, Path(out), precision, channels_last)))
        network = trainer.objective.network.eval()
        x = image.contiguous(memory_format=torch.channels_last) if channels_last else image
        half = precision == "bf16"

        def infer(network=network, x=x, half=half):
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=half):
                network(x)

        memory = {}
        with peak_memory(device, memory):
            gpu, host = timings(infer, device, args.repeats, args.warmup)
        rate = args.batch * 1e3 / host
        baseline = baseline or rate
        print(f"   {name:22s} {gpu:8.1f} ms (device) {host:8.1f} ms (host) {rate:8.1f} images/s "
              f"{rate / baseline:5.2f}× fp32  peak {memory['peak']}")
        del trainer, network


def data_loading(args, device: torch.device, trainer: Trainer, step_rate: float | None) -> None:
    """Section 4: images/s of the trainer's DataLoader, batches to the device included."""
    from syndist.pipeline import to_device

    loader = trainer.train_loader
    print(f"4. data loading: {trainer.workers} worker(s), pin_memory={loader.pin_memory}, "
          f"persistent_workers={loader.persistent_workers}, "
          f"{'a WoodScape-layout folder' if args.data else 'synthetic frames rendered on the fly'}:")
    updates = trainer.batches()
    next(updates)  # the workers start, and the first batch
    start = time.perf_counter()
    for _ in range(args.loader_batches):
        for batch in next(updates):
            to_device(batch, device)
    synchronise(device)
    rate = args.loader_batches * args.batch / (time.perf_counter() - start)
    against = f", {rate / step_rate:.2f}× the fastest training step's {step_rate:.1f}" if step_rate else ""
    print(f"   {rate:8.1f} images/s over {args.loader_batches} batch(es){against}")


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-12)).item()


def fast_layers(device: torch.device) -> None:
    """Section 5: the fast layers under autocast against their unfold versions in float32."""
    from syndist.models.attention import LocalSelfAttention, local_attention_offsets
    from syndist.models.pac import PixelAdaptiveConv2d, pixel_adaptive_conv2d_reference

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
    print("5. fast layers under autocast against their unfold versions in float32 (max |Δ| / max |reference|):")
    dtypes = (torch.bfloat16, torch.float16) if device.type == "cuda" else (torch.bfloat16,)
    for dtype in dtypes:
        for name, (fast, unfold, inputs) in cases.items():
            leaf = inputs.clone().requires_grad_()
            reference = unfold(leaf)
            (grad_reference,) = torch.autograd.grad(reference.square().mean(), leaf)
            with torch.autocast(device.type, dtype=dtype):
                out = fast(leaf)
                (grad,) = torch.autograd.grad(out.float().square().mean(), leaf)
            label = str(dtype).removeprefix("torch.")
            print(f"   {label:9s} {name:20s} output {relative_difference(out, reference):.1e} ({out.dtype}), "
                  f"∂/∂input {relative_difference(grad, grad_reference):.1e}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=("cuda", "cpu"), default="cuda",
                        help="cpu: every section once, to check the script (no timing worth reading)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--loader-batches", type=int, default=6, help="batches timed in the data-loading section")
    parser.add_argument("--data", default=None, help="a WoodScape-layout folder (default: synthetic, on the fly)")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("CUDA is not available on this machine: nothing to measure (bench/gpu.py needs a GPU; "
              "--device cpu checks the script on the CPU).")
        return 0
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
        print(f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}")
    else:
        print(f"CPU, torch {torch.__version__}: a check of the script, not a measurement")
    with tempfile.TemporaryDirectory() as out:
        loader_trainer = Trainer(load_config(None, settings(args, Path(out))))
        batches = first_batch(loader_trainer)
        synchronisations(args, device, batches)
        rates = training(args, device, batches)
        inference(args, device, batches)
        data_loading(args, device, loader_trainer, max(rates.values()) if rates else None)
    fast_layers(device)
    if rates:
        best = max(rates, key=rates.get)
        print(f"fastest training variant: {best} ({rates[best]:.1f} images/s, {rates[best] / rates['fp32']:.2f}× fp32)"
              if "fp32" in rates else f"fastest training variant: {best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
