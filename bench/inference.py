"""Forward-only latency of SynDistNet-R18 at 512×256 on the CPU: eager, torch.compile, ONNX Runtime.

One table, one row per way of running the same network (``eval()``, batch 1 by default), each the median of
``--repeats`` interleaved runs after a warm-up, with the largest difference of its distance output from the
eager one. ``torch.compile`` needs a C++ compiler (inductor's CPU backend); ONNX Runtime needs the
``onnxruntime`` and ``onnx`` packages. A row whose requirement is missing says so instead of a time.

Run: ``.venv/bin/python bench/inference.py`` (``--width``, ``--height``, ``--batch``, ``--repeats``).
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from _load import interleaved_medians, load_average

from syndist.models.syndistnet import SynDistNet, SynDistNetConfig


class DistanceAndLogits(torch.nn.Module):
    """The network with tensor outputs only (what ``torch.onnx.export`` and a deployment need)."""

    def __init__(self, net: SynDistNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(image)
        return out["distance"], out["semantic"]


def eager(model: torch.nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda image: model(image)[0]


def compiled(model: torch.nn.Module, image: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    function = torch.compile(model)
    start = time.perf_counter()
    with torch.no_grad():
        function(image)  # the first call compiles
    print(f"torch.compile: first call (compilation) {time.perf_counter() - start:.1f} s")
    return lambda x: function(x)[0]


def onnx_runtime(model: torch.nn.Module, image: torch.Tensor, folder: Path) -> Callable[[torch.Tensor], torch.Tensor]:
    import onnxruntime

    path = folder / "syndistnet.onnx"
    torch.onnx.export(model, (image,), str(path), input_names=["image"], output_names=["distance", "semantic"],
                      dynamo=False)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = torch.get_num_threads()
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return lambda x: torch.from_numpy(session.run(["distance"], {"image": x.numpy()})[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.manual_seed(0)
    model = DistanceAndLogits(SynDistNet(SynDistNetConfig())).eval()
    image = torch.rand(args.batch, 3, args.height, args.width)
    print(f"SynDistNet-R18 forward, batch {args.batch}, {args.width}×{args.height}, float32, CPU, "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}; {load_average()}")
    runners: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {"eager": eager(model)}
    missing: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as folder:
        try:
            runners["torch.compile"] = compiled(model, image)
        except Exception as error:  # no C++ compiler, or an operator inductor cannot lower
            missing["torch.compile"] = f"unavailable ({type(error).__name__}: {str(error).splitlines()[0][:80]})"
        if importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx"):
            try:
                runners["ONNX Runtime"] = onnx_runtime(model, image, Path(folder))
            except Exception as error:
                missing["ONNX Runtime"] = f"export failed ({type(error).__name__}: {str(error).splitlines()[0][:80]})"
        else:
            missing["ONNX Runtime"] = "not installed (pip install onnx onnxruntime)"
        with torch.no_grad():
            reference = runners["eager"](image)
            differences = {name: (run(image) - reference).abs().max().item() for name, run in runners.items()}
            medians = interleaved_medians({name: (lambda run=run: run(image)) for name, run in runners.items()},
                                          args.repeats)
    print(f"{'runtime':16s} {'median latency':>15s} {'× eager':>8s} {'max |Δ distance|':>17s}")
    for name, seconds in medians.items():
        print(f"{name:16s} {seconds * 1e3:12.1f} ms {seconds / medians['eager']:8.2f} {differences[name]:14.1e} m")
    for name, reason in missing.items():
        print(f"{name:16s} {reason}")
    print(load_average())


if __name__ == "__main__":
    main()
