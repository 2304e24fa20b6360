"""Typical wrong answers to exercises/06_semantic_guidance.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

_KERNEL = """
B, D, H, W = guide.shape
padded = F.pad(guide, (1, 1, 1, 1))
neighbour = padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
kernel = torch.exp(-0.5 * (guide - neighbour).pow(2).sum(1, keepdim=True) / sigma**2)
inside = F.pad(torch.ones(1, 1, H, W), (1, 1, 1, 1))[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
return kernel * inside
"""

_PAC = """
B, C, H, W = x.shape
padded = F.pad(x, (1, 1, 1, 1))
out = bias.view(1, -1, 1, 1).expand(B, -1, H, W).clone()
for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
        shifted = padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
        kernel = kernel_at_offset(guide, sigma, dy, dx)
        out = out + F.conv2d(kernel * shifted, weight[:, :, 1 + dy : 2 + dy, 1 + dx : 2 + dx])
return out
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "no zero outside the image: the padding's zero features count as a neighbour": {
        1: _KERNEL.replace("return kernel * inside", "return kernel")
    },
    "the neighbour at (i − dy, j − dx)": {
        1: _KERNEL.replace("padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]",
                           "padded[:, :, 1 - dy : 1 - dy + H, 1 - dx : 1 - dx + W]")
    },
    "σ² instead of 2σ² in the exponent": {1: _KERNEL.replace("-0.5 * ", "-")},
    "the weight flipped, as in a textbook convolution": {
        2: _PAC.replace("weight[:, :, 1 + dy : 2 + dy, 1 + dx : 2 + dx]",
                        "weight[:, :, 1 - dy : 2 - dy, 1 - dx : 2 - dx]")
    },
    "forgets the bias": {2: _PAC.replace("bias.view(1, -1, 1, 1).expand(B, -1, H, W).clone()", "0")},
    "calls the package: syndist.models.pac.adaptive_kernel": {
        1: """
from syndist.models.pac import adaptive_kernel

return adaptive_kernel(guide, sigma, 3)[:, 1 + dy, 1 + dx].unsqueeze(1)
"""
    },
    "calls the package: syndist.models.pac.pixel_adaptive_conv2d": {
        2: """
from syndist.models.pac import pixel_adaptive_conv2d

return pixel_adaptive_conv2d(x, guide, weight, bias, sigma)
"""
    },
    "log base 10 instead of the natural log": {3: "sigma_for_one_percent = 1 / math.sqrt(math.log10(100))\n"},
    "‖F_ij − F_ab‖² taken as 1, not 2": {3: "sigma_for_one_percent = 1 / math.sqrt(2 * math.log(100))\n"},
}
