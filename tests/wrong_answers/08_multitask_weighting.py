"""Typical wrong answers to exercises/08_multitask_weighting.py: tests/test_exercises.py checks that the exercise
rejects each."""
WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "forgets the 2 in L/(2σ²)": {1: "return loss / sigma**2 + torch.log1p(sigma)\n"},
    "calls the package: syndist.mtl.regulariser for log(1 + σ)": {
        1: "from syndist.mtl import regulariser\n\nreturn loss / (2 * sigma**2) + regulariser(2 * sigma.log())\n"},
    "calls the package: syndist.mtl.optimal_sigma": {
        2: "from syndist.mtl import optimal_sigma\n\nreturn optimal_sigma(loss)\n"},
    "takes Kendall's optimum, σ² = L": {2: "return loss.sqrt()\n"},
    "takes OmniDet's optimum, 2σ⁴ = L(1 + σ²)": {2: "return ((loss + (loss**2 + 8 * loss).sqrt()) / 4).sqrt()\n"},
    "uses the small-loss limit σ = L^(1/3)": {2: "return loss ** (1 / 3)\n"},
    "drops a power of σ: Newton on σ² − Lσ − L": {2: (
        "sigma = 1 + loss\n"
        "for _ in range(30):\n"
        "    sigma = sigma - (sigma**2 - loss * sigma - loss) / (2 * sigma - loss)\n"
        "return sigma\n")},
    "stops after one Newton step": {2: (
        "sigma = 1 + loss\n"
        "return sigma - (sigma**3 - loss * sigma - loss) / (3 * sigma**2 - loss)\n")},
}
