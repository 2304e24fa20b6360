"""Typical wrong answers to exercises/10_ablations.py: tests/test_exercises.py checks that the exercise rejects each."""

_PAIRED = """\
seeds = sorted(set(a) & set(b), key=int)
sign = -1.0 if metric in ("a1", "a2", "a3", "miou") else 1.0
d = np.array([sign * (a[s][metric] - b[s][metric]) for s in seeds], dtype=np.float64)
"""

WRONG_ANSWERS = {
    "the wrong network: the MTL baseline, without semantic guidance": {1: """\
ALPHA_15 = AblationRow(
    "SynDistNet, fixed α = 1.5", "mtl_baseline",
    {"loss.robust": "fixed", "loss.alpha": 1.5, "masking.use_masking": True}, ("robust",))
"""},
    "leaves the mask to the base configuration": {1: """\
ALPHA_15 = AblationRow("SynDistNet, fixed α = 1.5", "syndistnet", {"loss.robust": "fixed", "loss.alpha": 1.5},
                       ("robust",))
"""},
    "sets α but leaves the loss adaptive": {1: """\
ALPHA_15 = AblationRow("SynDistNet, fixed α = 1.5", "syndistnet", {"loss.alpha": 1.5, "masking.use_masking": True},
                       ("robust",))
"""},
    "unpaired: the spread of the two rows' values, not of the differences": {2: _PAIRED + """\
spread = np.sqrt(np.var([a[s][metric] for s in seeds], ddof=1) + np.var([b[s][metric] for s in seeds], ddof=1))
return d, float(d.mean()), float(spread)
"""},
    "the population std (ddof = 0)": {2: _PAIRED + "return d, float(d.mean()), float(d.std())\n"},
    "the mean over each row's own seeds, not over the common ones": {2: _PAIRED + """\
mean = sign * (np.mean([a[s][metric] for s in a]) - np.mean([b[s][metric] for s in b]))
return d, float(mean), float(d.std(ddof=1))
"""},
    "pairs the runs by position, not by seed": {2: """\
sign = -1.0 if metric in ("a1", "a2", "a3", "miou") else 1.0
pairs = zip(sorted(a, key=int), sorted(b, key=int))
d = np.array([sign * (a[s][metric] - b[t][metric]) for s, t in pairs], dtype=np.float64)
return d, float(d.mean()), float(d.std(ddof=1))
"""},
    "a − b for every metric, accuracies included": {2: """\
seeds = sorted(set(a) & set(b), key=int)
d = np.array([a[s][metric] - b[s][metric] for s in seeds], dtype=np.float64)
return d, float(d.mean()), float(d.std(ddof=1))
"""},
    "two standard deviations instead of two standard errors": {3: """\
d, mean, std = paired_difference(a, b, metric)
return bool(mean > 2 * std)
"""},
}
