"""SynDistNet's inference network on the CPU: onnxruntime against PyTorch eager, measured in one run.

The network is ``SynDistNet()`` (ResNet-18 with local self-attention, semantic decoder, PAC-guided distance
decoder; random weights: latency does not depend on them), batch 1, at ``--size`` (default 512×256, the
paper's WoodScape input), float32. Three variants, each timed as the median of ``--repeats`` forward passes
after a warm-up, the variants alternating so that load from other processes hits them alike:

* **PyTorch eager, fast layers**: the network as it trains (``torch.no_grad``, eval mode);
* **PyTorch eager, exportable layers**: the same with attention and PAC in their unfold forms, the graph
  that is exported;
* **onnxruntime**: the exported ONNX model (``syndist.onnx_export.export_onnx``), CPU execution provider, all
  graph optimisations.

Every variant runs on ``--threads`` intra-op threads (PyTorch's ``torch.set_num_threads``, onnxruntime's
``intra_op_num_threads``). It prints the medians and the ratios to PyTorch eager (fast layers), and the
largest difference between the outputs of onnxruntime and PyTorch.

Run: ``.venv/bin/python bench/onnx.py [--size 512x256] [--threads 1] [--repeats 5]``.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from _timing import wall_times  # bench/ is on the path when this file runs as a script

# This file's own name would shadow the onnx package that the exporter imports: take bench/ off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse
import tempfile
import time

import numpy as np
import torch

from syndist.models.syndistnet import SynDistNet
from syndist.onnx_export import export_onnx, exportable_layers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="512x256", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    import onnxruntime as ort

    width, height = (int(v) for v in args.size.split("x"))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = SynDistNet().eval()
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(1))
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        path = export_onnx(model, Path(folder) / "syndistnet.onnx", width, height)
        export_seconds = time.perf_counter() - start
        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    feed = {"image": image.numpy()}

    def eager():
        with torch.no_grad():
            return model(image)

    def eager_exportable():
        with torch.no_grad(), exportable_layers(model):
            return model(image)

    variants = {"PyTorch eager, fast layers": eager, "PyTorch eager, exportable layers": eager_exportable,
                "onnxruntime": lambda: session.run(None, feed)}
    times = {name: [] for name in variants}
    for function in variants.values():  # warm-up
        function()
    for _ in range(args.repeats):  # interleaved: one timed call of each variant per round
        for name, function in variants.items():
            times[name] += wall_times(function, 1, warm_up=False)
    expected = eager()
    distance, semantic = session.run(None, feed)
    print(f"SynDistNet (ResNet-18, attention, PAC) at {width}×{height}, batch 1, {args.threads} thread(s), "
          f"median of {args.repeats}; export took {export_seconds:.1f} s")
    baseline = statistics.median(times["PyTorch eager, fast layers"])
    for name, values in times.items():
        median = statistics.median(values)
        print(f"  {name:<34s} {median * 1000:8.1f} ms   ×{baseline / median:.2f} the speed of PyTorch eager")
    print(f"  largest difference onnxruntime − PyTorch: distance "
          f"{np.abs(distance - expected['distance'].numpy()).max():.2e} m, semantic logits "
          f"{np.abs(semantic - expected['semantic'].numpy()).max():.2e}")


if __name__ == "__main__":
    main()
