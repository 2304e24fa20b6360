"""SynDistNet-R18 against a plain ResNet-18 encoder-decoder of the same size, on the CPU.

The baseline is ``ablation_configs()["distance_only"]``: a ResNet-18 without attention and the
monodepth2-style distance decoder with plain 3×3 convolutions (no semantic head, no guidance), the same
widths as SynDistNet's. Between the two, the script also times the shared-encoder MTL baseline (both
decoders, no guidance, attention on), and SynDistNet without attention, so that the cost of each part of
SynDistNet can be read off.

Times are medians of ``--repeats`` runs after a warm-up, the networks' runs interleaved so that a change of
load hits all alike: *forward* in ``eval()`` mode under ``torch.no_grad()`` (inference), *forward + backward*
in ``train()`` mode with a loss on every output (the distance at every scale and the logits). Timed at each
thread count of ``--threads`` (default: 1, then PyTorch's default), **quiet and beside a competing load**
(``bench/_load.py``: a 2-thread PyTorch job of this benchmark's own, stopped at the end; ``--load quiet`` or
``--load loaded`` for one of the two). ``--channels-last`` runs every network in the channels-last memory
format.

Run: ``.venv/bin/python bench/network.py`` (``--width 512 --height 256 --batch 1`` by default).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch
from _load import load_average, quiet_and_loaded

from syndist.models.syndistnet import SynDistNet, SynDistNetConfig, ablation_configs


def networks() -> dict[str, SynDistNetConfig]:
    rows = ablation_configs(depth=18)
    return {
        "plain R18 encoder-decoder": rows["distance_only"],
        "MTL baseline (attn, 2 decoders)": rows["mtl_baseline"],
        "SynDistNet without attention": replace(rows["syndistnet"], use_attention=False),
        "SynDistNet-R18": rows["syndistnet"],
    }


def loss_of(out: dict) -> torch.Tensor:
    """A scalar touching every output, so that backward runs through every branch."""
    loss = torch.zeros(())
    for distance in out.get("distance_scales", []):
        loss = loss + distance.mean()
    if "semantic" in out:
        loss = loss + out["semantic"].square().mean()
    return loss


def forward(net: SynDistNet, image: torch.Tensor) -> None:
    net.eval()
    with torch.no_grad():
        net(image)


def forward_backward(net: SynDistNet, image: torch.Tensor) -> None:
    net.train()
    net.zero_grad(set_to_none=True)
    loss_of(net(image)).backward()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", default="1,0",
                        help="comma-separated torch thread counts to time at (0: PyTorch's default)")
    parser.add_argument("--load", choices=["quiet", "loaded", "both"], default="both",
                        help="time without and/or beside a competing 2-thread job")
    parser.add_argument("--channels-last", action="store_true", help="channels-last memory format")
    args = parser.parse_args()
    default_threads = torch.get_num_threads()
    torch.manual_seed(0)
    memory_format = torch.channels_last if args.channels_last else torch.contiguous_format
    nets = {name: SynDistNet(config).to(memory_format=memory_format) for name, config in networks().items()}
    image = torch.rand(args.batch, 3, args.height, args.width).contiguous(memory_format=memory_format)
    baseline = next(iter(nets))
    print(f"{load_average()} before the run")
    for threads in (int(t) or default_threads for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        print(f"\nbatch {args.batch}, {args.width}×{args.height}, float32, CPU, {threads} thread(s), median of "
              f"{args.repeats}{', channels-last' if args.channels_last else ''}")
        results = {}
        for label, run in (("forward", forward), ("forward + backward", forward_backward)):
            steps = {name: (lambda net=net, run=run: run(net, image)) for name, net in nets.items()}
            for condition, medians in quiet_and_loaded(steps, args.repeats, args.load).items():
                results[f"{label}, {condition}"] = medians
        print(f"{'network':32s} {'params':>8s} " + " ".join(f"{label:>26s}" for label in results))
        for name, net in nets.items():
            parameters = sum(p.numel() for p in net.parameters()) / 1e6
            cells = [f"{r[name] * 1e3:7.0f} ms = {r[name] / r[baseline]:4.2f} ×" for r in results.values()]
            print(f"{name:32s} {parameters:6.2f} M " + " ".join(f"{c:>26s}" for c in cells))
    print(f"\n{load_average()} after the run")
    torch.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
