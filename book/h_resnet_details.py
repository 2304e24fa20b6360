# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # H · The ResNet in detail: torchvision's names, the classifier and ImageNet weights
#
# Chapter 05 writes ResNet-18 and ResNet-50 out, block by block, with exactly torchvision's attribute names
# (`conv1`, `bn1`, `layer1.0.conv1`, `layer2.0.downsample.0`, `fc`, …), so that an ImageNet checkpoint saved
# by `torchvision.models.resnet18().state_dict()` fits parameter for parameter (He et al., 2016). Encoders
# of self-supervised depth networks are customarily initialised from ImageNet (monodepth2, Godard et al.,
# 2019, which SynDistNet's baseline follows), and the pose network reads two stacked frames. This appendix
# holds the plumbing that makes both work:
#
# 1. the classifier `ResNet`, torchvision's shape, whose parameter counts must be torchvision's;
# 2. loading a checkpoint into an encoder that has no classifier, a stem for $k$ frames, and attention
#    layers that have no ImageNet weights, strictly: every key of the file accounted for.
#
# It exports into `syndist.models.resnet`; the test suite also compares every name and shape against
# torchvision's, frozen from `torchvision.models.resnet18().state_dict()`.

# %%
#| hide
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from torch import nn

from syndist.grading import check, compare
from syndist.models.resnet import AttentionPlacement, ResNetEncoder
from syndist.validation import check_shape, weights_mismatch

torch.manual_seed(0)

# %% [markdown]
# ## 1 · The classifier, and the `fc` question
#
# A torchvision checkpoint holds the classifier `fc.weight` (1000×512 for R18) and
# `fc.bias`. The encoder has no classifier, and pretending otherwise (an unused `fc` inside the encoder)
# would put 0.5–2 M dead parameters in every optimiser. So `ResNet` (the classifier, torchvision's shape)
# loads a full checkpoint with `strict=True`, and `ResNetEncoder.load_imagenet` **strips exactly
# `fc.weight` and `fc.bias`** (and nothing else) before loading the rest with `strict=True`. When the
# encoder has attention layers, the 3×3 kernels they replace are dropped too, by name, and the load is
# checked to have left out exactly the attention layers' own parameters, nothing more, nothing less.
#
# A checkpoint older than PyTorch 0.4 has no `num_batches_tracked` buffers; batch norm fills them in.

# %%
#| export models.resnet
IMAGENET_FILES = {18: "resnet18-f37072fd.pth", 50: "resnet50-0676ba61.pth"}
"""torchvision's ImageNet weights of each depth (``ResNet18_Weights.IMAGENET1K_V1``, ``ResNet50_Weights.
IMAGENET1K_V1``), from https://download.pytorch.org/models/: syndist never downloads them."""


def _load_state_dict(source: str | Path | dict) -> dict[str, torch.Tensor]:
    if isinstance(source, dict):
        return dict(source)
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained: {path}: no such file; it names torchvision's ImageNet weights, which "
                                f"syndist never downloads: fetch {', '.join(IMAGENET_FILES.values())} (by the "
                                "encoder's depth) from https://download.pytorch.org/models/ once and give its path")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a pickle with code, a truncated zip, a text file: one message
        raise ValueError(f"pretrained: {path}: not a state_dict written by torch.save ({type(error).__name__})") \
            from None
    if not isinstance(state, dict):
        raise ValueError(f"pretrained: expected a file holding a state_dict, got a {type(state).__name__}")
    return dict(state)


def stem_for_frames(weight: torch.Tensor, in_frames: int) -> torch.Tensor:
    """ImageNet's stem kernel for ``in_frames`` stacked RGB frames: repeated along the inputs, divided by k.

    Args:
        weight: ``64×3×7×7`` kernel.
        in_frames: k.

    Returns:
        ``64×3k×7×7``; convolving k identical frames with it equals convolving one with ``weight``.
    """
    check_shape("weight", weight, "O×3×S×S")
    return weight.repeat(1, in_frames, 1, 1) / in_frames


def load_imagenet_into(encoder: ResNetEncoder, source: str | Path | dict) -> None:
    """Load torchvision ImageNet weights (a ``.pth`` path or a ``state_dict``) into ``encoder``, strictly.

    ``fc.weight`` and ``fc.bias`` (the classifier, which an encoder does not have) are stripped, and
    ``conv1.weight`` is adapted to ``in_frames`` (``stem_for_frames``). Without attention, the rest
    loads with ``strict=True``. With attention, the 3×3 kernels ``…conv2.weight`` that attention layers
    replace are dropped too, and the load must leave out exactly the attention layers' own parameters
    (they keep their initialisation); any other missing or unexpected key raises.

    Checkpoints older than PyTorch 0.4 have no ``num_batches_tracked`` buffers; batch norm fills them in.

    Raises:
        FileNotFoundError: no such file (naming it, and torchvision's files). ValueError: naming the file: not
            a state dict, or one of another architecture (its missing and unexpected keys, and the tensors of
            another shape). RuntimeError: a state dict given as a dict that does not fit.
    """
    state = _load_state_dict(source)
    for name in ("fc.weight", "fc.bias"):
        state.pop(name, None)
    if encoder.in_frames != 1 and "conv1.weight" in state and state["conv1.weight"].dim() == 4:
        state["conv1.weight"] = stem_for_frames(state["conv1.weight"], encoder.in_frames)
    attention = encoder.attention_layers()
    replaced = {name.removesuffix(".attention") + ".weight" for name in attention}
    own = {f"{name}.{p}" for name, m in attention.items() for p, _ in m.named_parameters()}
    if not isinstance(source, dict):  # a file: say which, and which keys, before loading anything
        optional = own | {k for k in encoder.state_dict() if k.endswith("num_batches_tracked")}
        mismatch = weights_mismatch(encoder, {k: v for k, v in state.items() if k not in replaced}, optional=optional)
        if mismatch:
            raise ValueError(f"pretrained: {source}: not torchvision's ImageNet ResNet-{encoder.depth} (expected "
                             f"{IMAGENET_FILES[encoder.depth]} or the same keys): {mismatch}")
    if not attention:
        encoder.load_state_dict(state, strict=True)
        return
    for name in replaced:
        state.pop(name, None)
    result = encoder.load_state_dict(state, strict=False)
    if set(result.missing_keys) != own or result.unexpected_keys:
        raise RuntimeError(
            "load_imagenet: the checkpoint does not fit this encoder: "
            f"missing {sorted(set(result.missing_keys) - own)}, unexpected {sorted(result.unexpected_keys)}"
        )


class ResNet(ResNetEncoder):
    """torchvision's ImageNet classifier shape: the encoder plus global average pooling and ``fc``.

    Its ``state_dict`` has exactly the keys (and shapes) of ``torchvision.models.resnet18()`` /
    ``resnet50()``, so a torchvision checkpoint loads with ``load_state_dict(..., strict=True)``.

    Shape:
        ``B×3k×H×W`` images in [0, 1] → ``B×num_classes`` logits.
    """

    def __init__(self, depth: int = 18, in_frames: int = 1, num_classes: int = 1000,
                 attention: bool | AttentionPlacement = False):
        super().__init__(depth, in_frames, attention)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(self.channels[-1], num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = super().forward(x)[-1]
        return self.fc(self.avgpool(features).flatten(1))


# %% [markdown]
# The parameter counts of torchvision's ResNet-18 and ResNet-50 are famous numbers, 11 689 512 and
# 25 557 032; ours must have exactly those. Where they sit is the figure: nine tenths of ResNet-18's
# parameters are in its last two stages, the ones where chapter 05 puts attention, and ResNet-50's classifier
# alone is 2 M.

# %%
from syndist.models.resnet import ResNet, load_imagenet_into, stem_for_frames

parts = {}
for depth, expected in [(18, 11_689_512), (50, 25_557_032)]:
    model = ResNet(depth)
    count = sum(p.numel() for p in model.parameters())
    check(count == expected, f"ResNet-{depth} has torchvision's {expected:,} parameters "
          f"({len(model.state_dict())} state_dict entries)")
    parts[depth] = {name: sum(p.numel() for p in getattr(model, name).parameters()) / 1e6
                    for name in ("conv1", "layer1", "layer2", "layer3", "layer4", "fc")}

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(8, 3.2))
names = list(parts[18])
for shift, depth in [(-0.2, 18), (0.2, 50)]:
    ax.bar([i + shift for i in range(len(names))], [parts[depth][n] for n in names], width=0.4,
           label=f"ResNet-{depth}")
ax.set_xticks(range(len(names)), ["stem conv1", "stage 1", "stage 2", "stage 3", "stage 4", "classifier fc"])
ax.set_ylabel("parameters (millions)")
ax.set_title("where a ResNet's parameters are (batch norms included in their stages)", fontsize=10)
ax.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2 · Loading ImageNet weights, and the k-frame stem
#
# `ResNetEncoder(pretrained=path)` and `ResNetEncoder.load_imagenet` call `load_imagenet_into`. Its stem
# rule, `stem_for_frames`, repeats the $64\times3\times7\times7$ kernel $k$ times along the input channels and
# divides it by $k$: for $k$ identical frames $x$, $\sum_{f=1}^{k} (W/k) * x = W * x$.

# %% [markdown]
# No download happens at run time: `pretrained` is a path to a file you downloaded once (torchvision's
# `resnet18-f37072fd.pth`, for instance). Here a classifier with random weights stands in for it, saved
# to a temporary file. The classifier loads it strictly; the encoder strips `fc`; and a two-frame encoder
# fed the same frame twice must give the one-frame encoder's features, to rounding.

# %%
torch.manual_seed(0)
imagenet_like = ResNet(18)
with tempfile.TemporaryDirectory() as folder:
    path = Path(folder) / "resnet18-imagenet.pth"
    torch.save(imagenet_like.state_dict(), path)
    classifier = ResNet(18)
    classifier.load_state_dict(torch.load(path, weights_only=True), strict=True)
    one_frame = ResNetEncoder(18, pretrained=path).eval()
    two_frames = ResNetEncoder(18, in_frames=2, pretrained=path).eval()
    with_attention = ResNetEncoder(18, attention=True, pretrained=path).eval()

# in float64, so that the sum of two half kernels against the whole one differs by rounding only (in float32
# the difference grows through 18 layers to about 1e-5, and depends on the convolution algorithm chosen)
image = torch.rand(1, 3, 64, 96, dtype=torch.float64)
with torch.no_grad():
    f_one = one_frame.double()(image)
    f_two = two_frames.double()(torch.cat([image, image], dim=1))
for level, (a, b) in enumerate(zip(f_one, f_two)):
    compare(f"level {level}: two frames of the same image against one frame", b, a, atol=1e-10, rtol=1e-10)
check(torch.equal(with_attention.layer3[0].conv1.weight, imagenet_like.layer3[0].conv1.weight),
      "the encoder with attention keeps the checkpoint's other weights")
print("attention layers (randomly initialised, the rest ImageNet's):", list(with_attention.attention_layers()))
compare("the two-frame stem on k identical frames", stem_for_frames(imagenet_like.conv1.weight, 2).sum(1),
        imagenet_like.conv1.weight.sum(1), atol=1e-6, rtol=1e-6)

# %% [markdown]
# A checkpoint that does not fit raises instead of loading half: here a ResNet-50's weights into a
# ResNet-18 encoder.

# %%
try:
    load_imagenet_into(ResNetEncoder(18), ResNet(50).state_dict())
    refused = False
except RuntimeError as error:
    refused = True
    print("refused:", str(error).splitlines()[0][:120], "…")
check(refused, "a ResNet-50 checkpoint does not load into a ResNet-18 encoder")

# %% [markdown]
# ## Summary
#
# - With torchvision's attribute names, `ResNet` loads a torchvision checkpoint with `strict=True`, and has
#   torchvision's 11 689 512 (R18) and 25 557 032 (R50) parameters.
# - `load_imagenet_into` strips exactly `fc.weight` and `fc.bias`, adapts the stem to $k$ frames (repeat and
#   divide by $k$), drops the 3×3 kernels that attention replaces, and checks that what is left out is
#   exactly the attention layers' own parameters.
#
# ## References
#
# - K. He, X. Zhang, S. Ren, J. Sun. *Deep Residual Learning for Image Recognition.* CVPR 2016.
# - C. Godard, O. Mac Aodha, M. Firman, G. Brostow. *Digging into Self-Supervised Monocular Depth
#   Estimation.* ICCV 2019 (ImageNet initialisation, the two-frame pose encoder).
# - torchvision's `resnet18`/`resnet50` (the reference parameter names and shapes).
