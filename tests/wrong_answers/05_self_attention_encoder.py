"""Typical wrong answers to exercises/05_self_attention_encoder.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

_START = """
_, _, H, W = x.shape
p, heads = layer.kernel_size // 2, layer.heads
d = layer.out_channels // heads
W_q, W_k, W_v = (conv.weight[:, :, 0, 0] for conv in (layer.query, layer.key, layer.value))
q = W_q @ x[0, :, i, j]
"""

_IN_IMAGE = """
neighbours = [(a, b) for a in range(i - p, i + p + 1) for b in range(j - p, j + p + 1)
              if 0 <= a < H and 0 <= b < W]
keys = torch.stack([W_k @ x[0, :, a, b] for a, b in neighbours])
values = torch.stack([W_v @ x[0, :, a, b] for a, b in neighbours])
"""

_PER_HEAD = """
z = torch.empty(layer.out_channels)
for h in range(heads):
    c, half = slice(h * d, (h + 1) * d), slice(h * d // 2, (h + 1) * d // 2)
    rel = torch.stack([torch.cat([layer.rel_rows[half, a - i + p], layer.rel_cols[half, b - j + p]])
                       for a, b in neighbours])
    weights = ((keys[:, c] + rel) @ q[c]).softmax(dim=0)
    z[c] = weights @ values[:, c]
return z
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "the softmax over all k×k taps, the image zero-padded": {
        1: _START + """
padded = torch.nn.functional.pad(x[0], (p, p, p, p))
neighbours = [(a, b) for a in range(i - p, i + p + 1) for b in range(j - p, j + p + 1)]
keys = torch.stack([W_k @ padded[:, a + p, b + p] for a, b in neighbours])
values = torch.stack([W_v @ padded[:, a + p, b + p] for a, b in neighbours])
""" + _PER_HEAD
    },
    "one embedding for all channels, then cut into heads (rows for the first heads, columns for the rest)": {
        1: _START + _IN_IMAGE + """
rel = torch.stack([torch.cat([layer.rel_rows[:, a - i + p], layer.rel_cols[:, b - j + p]]) for a, b in neighbours])
z = torch.empty(layer.out_channels)
for h in range(heads):
    c = slice(h * d, (h + 1) * d)
    weights = ((keys[:, c] + rel[:, c]) @ q[c]).softmax(dim=0)
    z[c] = weights @ values[:, c]
return z
"""
    },
    "forgets the relative embedding": {
        1: _START + _IN_IMAGE + """
z = torch.empty(layer.out_channels)
for h in range(heads):
    c = slice(h * d, (h + 1) * d)
    z[c] = (keys[:, c] @ q[c]).softmax(dim=0) @ values[:, c]
return z
"""
    },
    "the embedding indexed by b − j for the rows and a − i for the columns": {
        1: _START + _IN_IMAGE + _PER_HEAD.replace("rel_rows[half, a - i + p], layer.rel_cols[half, b - j + p]",
                                                  "rel_rows[half, b - j + p], layer.rel_cols[half, a - i + p]")
    },
    "calls the package: the layer's own forward": {1: "return layer(x)[0, :, i, j]\n"},
    "calls the package: the obvious implementation, local_attention_unfold": {
        1: """
from syndist.models.attention import local_attention_unfold, relative_embeddings

rel = relative_embeddings(layer.rel_rows, layer.rel_cols, layer.heads)
z = local_attention_unfold(layer.query(x), layer.key(x), layer.value(x), rel, layer.heads)
return z[0, :, i, j]
"""
    },
    "the whole window at the corner": {2: "corner_neighbours = 25\n"},
    "a 3×3 window's corner": {2: "corner_neighbours = 4\n"},
}
