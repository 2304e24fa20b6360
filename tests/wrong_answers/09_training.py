"""Typical wrong answers to exercises/09_training.py: tests/test_exercises.py checks that the exercise rejects each."""

WRONG_ANSWERS = {
    "calls the package: syndist.metrics.distance_metrics": {1: """\
from syndist.metrics import distance_metrics

metrics = distance_metrics(pred, gt, max_distance)
return metrics["abs_rel"], metrics["a1"]
"""},
    "averages over all pixels of the batch, not per image": {1: """\
valid = (gt > 1e-3) & (gt <= max_distance)
p, d = pred[valid].clamp(1e-3, max_distance), gt[valid]
return float(((p - d).abs() / d).mean()), float((torch.maximum(p / d, d / p) < 1.25).float().mean())
"""},
    "forgets the cap on the ground truth": {1: """\
rel, delta = [], []
for p, d in zip(pred, gt):
    valid = d > 1e-3
    if not valid.any():
        continue
    p, d = p[valid].clamp(1e-3, max_distance), d[valid]
    rel.append(((p - d).abs() / d).mean())
    delta.append((torch.maximum(p / d, d / p) < 1.25).float().mean())
return float(torch.stack(rel).mean()), float(torch.stack(delta).mean())
"""},
    "does not clamp the prediction": {1: """\
rel, delta = [], []
for p, d in zip(pred, gt):
    valid = (d > 1e-3) & (d <= max_distance)
    if not valid.any():
        continue
    p, d = p[valid], d[valid]
    rel.append(((p - d).abs() / d).mean())
    delta.append((torch.maximum(p / d, d / p) < 1.25).float().mean())
return float(torch.stack(rel).mean()), float(torch.stack(delta).mean())
"""},
    "divides by the prediction": {1: """\
rel, delta = [], []
for p, d in zip(pred, gt):
    valid = (d > 1e-3) & (d <= max_distance)
    if not valid.any():
        continue
    p, d = p[valid].clamp(1e-3, max_distance), d[valid]
    rel.append(((p - d).abs() / p).mean())
    delta.append((torch.maximum(p / d, d / p) < 1.25).float().mean())
return float(torch.stack(rel).mean()), float(torch.stack(delta).mean())
"""},
    "counts the pixels without ground truth": {1: """\
rel, delta = [], []
for p, d in zip(pred, gt):
    valid = d <= max_distance
    p, d = p[valid].clamp(1e-3, max_distance), d[valid].clamp_min(1e-3)
    rel.append(((p - d).abs() / d).mean())
    delta.append((torch.maximum(p / d, d / p) < 1.25).float().mean())
return float(torch.stack(rel).mean()), float(torch.stack(delta).mean())
"""},
}
