"""Typical wrong answers to exercises/04_photometric_losses.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "drops the 1/|α − 2| = 1/2 inside the log": {1: "return torch.log1p((x / scale) ** 2)\n"},
    "drops the prefactor |α − 2| → 2: half the limit": {1: "return 0.5 * torch.log1p(0.5 * (x / scale) ** 2)\n"},
    "Charbonnier without the − 1": {2: "return torch.sqrt((x / scale) ** 2 + 1)\n"},
    "Charbonnier on x, not x/c": {2: "return torch.sqrt(x**2 + 1) - 1\n"},
    "calls the package: syndist.robust_loss.general_loss at α = 0": {
        1: "from syndist.robust_loss import general_loss\n\nreturn general_loss(x, 0.0, scale)\n"},
    "calls the package: syndist.losses.general_loss (imported there from syndist.robust_loss) at α = 1": {
        2: "from syndist.losses import general_loss\n\nreturn general_loss(x, 1.0, scale)\n"},
    "calls kornia: kornia.losses.charbonnier_loss": {
        2: "return kornia.losses.charbonnier_loss(x / scale, torch.zeros_like(x))\n"},
    "α = 1/2: the exponent α/2 read as α": {3: "charbonnier_alpha = 0.5\n"},
    "α = 2, because Charbonnier is quadratic near 0": {3: "charbonnier_alpha = 2.0\n"},
}
