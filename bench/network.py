"""SynDistNet-R18 against a plain ResNet-18 encoder-decoder of the same size, on the CPU.

The baseline is ``ablation_configs()["distance_only"]``: a ResNet-18 without attention and the
monodepth2-style distance decoder with plain 3×3 convolutions (no semantic head, no guidance), the same
widths as SynDistNet's. SynDistNet has a second decoder of the same widths (the semantic one), so the
script also times the plain network with both decoders (``"distance_with_semantic_head"``: no attention, no
guidance), the shared-encoder MTL baseline (both decoders, attention on, no guidance) and SynDistNet without
attention, so that the cost of each part of SynDistNet can be read off; the last lines give SynDistNet-R18
against both plain networks.

``--parts`` times the parts of SynDistNet-R18 and of the plain network alone instead (forward + backward
of each, its inputs as leaves that require gradients, interleaved like the networks): the encoder with and
without attention, the semantic decoder, the distance decoder with and without its pixel-adaptive layers.
Their shares of SynDistNet-R18's forward + backward say where its time goes, and the last line gives the
distance decoder with guidance ÷ the plain one.

Times are medians of ``--repeats`` runs after a warm-up, the networks' runs interleaved so that a change of
load hits all alike: *forward* in ``eval()`` mode under ``torch.no_grad()`` (inference), *forward + backward*
in ``train()`` mode with a loss on every output (the distance at every scale and the logits). Timed at each
thread count of ``--threads`` (default: 1, then PyTorch's default), **quiet and beside a competing load**
(``bench/_load.py``: a 2-thread PyTorch job of this benchmark's own, stopped at the end; ``--load quiet`` or
``--load loaded`` for one of the two). ``--channels-last`` runs every network in the channels-last memory
format. ``--clock cpu`` times this process's CPU time instead of the wall clock: with one thread
(``--threads 1``) it leaves out the time that other jobs on a busy machine hold the core, so ratios measured
that way move less from run to run.

Run: ``.venv/bin/python bench/network.py`` (``--width 512 --height 256 --batch 1`` by default).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch
from _load import load_average, quiet_and_loaded

from syndist.models.decoders import DistanceDecoder, SemanticDecoder
from syndist.models.resnet import ResNetEncoder
from syndist.models.syndistnet import SynDistNet, SynDistNetConfig, ablation_configs


def networks() -> dict[str, SynDistNetConfig]:
    rows = ablation_configs(encoder_depth=18)
    return {
        "plain R18 encoder-decoder": rows["distance_only"],
        "plain R18, both decoders": rows["distance_with_semantic_head"],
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


def part_steps(image: torch.Tensor, memory_format: torch.memory_format) -> dict[str, object]:
    """Forward + backward of each part of SynDistNet-R18 and of the plain network, alone.

    The decoders get the encoder's features (and the distance decoder the semantic decoder's) as fresh
    leaves that require gradients, so that their backward passes compute what they compute inside the
    network; each part's loss is a scalar touching all its outputs.
    """
    config = SynDistNetConfig()
    encoders = {"plain": ResNetEncoder(18), "attention": ResNetEncoder(18, attention=True)}
    channels, widths = encoders["plain"].channels, config.decoder_channels
    semantic = SemanticDecoder(channels, config.num_classes, widths)
    decoders = {"plain": DistanceDecoder(channels, widths),
                "PAC": DistanceDecoder(channels, widths, guidance_channels=widths, init_sigma=config.init_sigma)}
    with torch.no_grad():
        features = encoders["attention"](image)
        guidance = semantic(features).features

    def leaves(tensors):
        return [t.detach().clone().requires_grad_() for t in tensors]

    def encoder_step(encoder):
        encoder.zero_grad(set_to_none=True)
        sum(f.mean() for f in encoder(image)).backward()

    def semantic_step():
        semantic.zero_grad(set_to_none=True)
        semantic(leaves(features)).logits.square().mean().backward()

    def distance_step(decoder, guided):
        decoder.zero_grad(set_to_none=True)
        decoder(leaves(features), leaves(guidance) if guided else None)[0].mean().backward()

    for module in (*encoders.values(), semantic, *decoders.values()):
        module.to(memory_format=memory_format).train()
    return {
        "encoder, plain": lambda: encoder_step(encoders["plain"]),
        "encoder, attention": lambda: encoder_step(encoders["attention"]),
        "semantic decoder": semantic_step,
        "distance decoder, plain": lambda: distance_step(decoders["plain"], False),
        "distance decoder, PAC": lambda: distance_step(decoders["PAC"], True),
    }


def print_parts(medians: dict[str, float], condition: str) -> None:
    """Each part's time and its share of the two networks' totals (the sums of their parts)."""
    plain = medians["encoder, plain"] + medians["distance decoder, plain"]
    parts = ("encoder, attention", "semantic decoder", "distance decoder, PAC")
    total = sum(medians[name] for name in parts)
    print(f"\n{condition}: forward + backward of each part alone")
    print(f"{'part':26s} {'ms':>8s} {'share of SynDistNet':>20s} {'÷ plain network':>16s}")
    for name, seconds in medians.items():
        share = f"{seconds / total * 100:5.1f} %" if name in parts else ""
        print(f"{name:26s} {seconds * 1e3:8.0f} {share:>20s} {seconds / plain:15.2f}×")
    print(f"{'sum, SynDistNet-R18':26s} {total * 1e3:8.0f} {'100.0 %':>20s} {total / plain:15.2f}×")
    print(f"{'sum, plain network':26s} {plain * 1e3:8.0f} {'':>20s} {1:15.2f}×")
    attention = medians["encoder, attention"] - medians["encoder, plain"]
    pac = medians["distance decoder, PAC"] - medians["distance decoder, plain"]
    print(f"extra over the plain network: semantic decoder {medians['semantic decoder'] / plain:.2f}×, "
          f"attention {attention / plain:+.2f}×, pixel-adaptive layers {pac / plain:+.2f}×")
    print(f"distance decoder with guidance ÷ plain distance decoder: "
          f"{medians['distance decoder, PAC'] / medians['distance decoder, plain']:.2f}×")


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
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="wall-clock time, or this process's CPU time (on one thread: robust to other jobs)")
    parser.add_argument("--parts", action="store_true",
                        help="time SynDistNet-R18's parts alone (encoder, decoders) instead of the networks")
    args = parser.parse_args()
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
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
              f"{args.repeats}{', channels-last' if args.channels_last else ''}, {args.clock} time")
        if args.parts:
            for condition, medians in quiet_and_loaded(part_steps(image, memory_format), args.repeats, args.load,
                                                         clock=clock).items():
                print_parts(medians, condition)
            continue
        results = {}
        for label, run in (("forward", forward), ("forward + backward", forward_backward)):
            steps = {name: (lambda net=net, run=run: run(net, image)) for name, net in nets.items()}
            for condition, medians in quiet_and_loaded(steps, args.repeats, args.load, clock=clock).items():
                results[f"{label}, {condition}"] = medians
        print(f"{'network':32s} {'params':>8s} " + " ".join(f"{label:>26s}" for label in results))
        for name, net in nets.items():
            parameters = sum(p.numel() for p in net.parameters()) / 1e6
            cells = [f"{r[name] * 1e3:7.0f} ms = {r[name] / r[baseline]:4.2f} ×" for r in results.values()]
            print(f"{name:32s} {parameters:6.2f} M " + " ".join(f"{c:>26s}" for c in cells))
        for plain in ("plain R18 encoder-decoder", "plain R18, both decoders"):
            ratios = ", ".join(f"{label} {r['SynDistNet-R18'] / r[plain]:.2f}×" for label, r in results.items())
            print(f"SynDistNet-R18 ÷ {plain}: {ratios}")
    print(f"\n{load_average()} after the run")
    torch.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
