"""Typical wrong answers to exercises/11_your_own_camera.py: tests/test_exercises.py checks that the exercise
rejects each."""
WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "returns the radius as the angle (no inversion)": {1: "return r.copy()\n"},
    "stops after one Newton step": {1: (
        "d1, d2, d3, d4 = D\n"
        "t2 = r * r\n"
        "value = r * (1 + d1 * t2 + d2 * t2**2 + d3 * t2**3 + d4 * t2**4) - r\n"
        "return r - value / (1 + 3 * d1 * t2 + 5 * d2 * t2**2 + 7 * d3 * t2**3 + 9 * d4 * t2**4)\n")},
    "calls the package: the inverse of θ_d inside syndist.camera": {1: (
        "from syndist.camera_opencv import _invert_increasing, _kannala_brandt_slope, kannala_brandt_radius\n\n"
        "return _invert_increasing(lambda t: kannala_brandt_radius(t, D), lambda t: _kannala_brandt_slope(t, D),\n"
        "                          r, 2.2)\n")},
    "calls the package: syndist.camera_opencv.fit_woodscape_to_opencv": {2: (
        "from syndist.camera_opencv import fit_woodscape_to_opencv\n\n"
        "f = float(np.median(target / np.maximum(theta, 1e-9)))\n"
        "k, *_ = fit_woodscape_to_opencv([[f, 0, 255.5], [0, f, 255.5], [0, 0, 1]], D, 512, 512)\n"
        "return np.array(k)\n")},
    "ignores the weights": {2: (
        "A = np.stack([theta, theta**2, theta**3, theta**4], axis=1)\n"
        "k, *_ = np.linalg.lstsq(A, target, rcond=None)\n"
        "return k\n")},
    "weighs by w instead of √w inside lstsq (minimises Σ w²·residual²)": {2: (
        "A = np.stack([theta, theta**2, theta**3, theta**4], axis=1)\n"
        "k, *_ = np.linalg.lstsq(A * weight[:, None], target * weight, rcond=None)\n"
        "return k\n")},
    "fits a constant term too": {2: (
        "A = np.stack([np.ones_like(theta), theta, theta**2, theta**3, theta**4], axis=1)\n"
        "root = np.sqrt(weight)\n"
        "k, *_ = np.linalg.lstsq(A * root[:, None], target * root, rcond=None)\n"
        "return k\n")},
    "fits only the odd powers, as OpenCV's model has": {2: (
        "A = np.stack([theta, theta**3], axis=1)\n"
        "root = np.sqrt(weight)\n"
        "c, *_ = np.linalg.lstsq(A * root[:, None], target * root, rcond=None)\n"
        "return np.array([c[0], 0.0, c[1], 0.0])\n")},
}
