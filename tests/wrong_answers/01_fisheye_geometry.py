"""Typical wrong answers to exercises/01_fisheye_geometry.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "the formula as written: ρ/χ is 0/0 on the optical axis": {
        1: """
        x, y, z = points.unbind(dim=1)
        chi = torch.sqrt(x * x + y * y)
        theta = torch.atan2(chi, z)
        return torch.stack([f * theta * x / chi + cx, f * theta * y / chi + cy], dim=1)
        """
    },
    "torch.where, but √0 on the axis: a NaN gradient there": {
        1: """
        x, y, z = points.unbind(dim=1)
        chi = torch.sqrt(x * x + y * y)
        off_axis = chi > 0
        theta = torch.atan2(chi, z)
        scale = torch.where(off_axis, f * theta / torch.where(off_axis, chi, torch.ones_like(chi)), f / z)
        return torch.stack([scale * x + cx, scale * y + cy], dim=1)
        """
    },
    "the axis branch f/z fed the real z: a NaN gradient at z = 0": {
        1: """
        x, y, z = points.unbind(dim=1)
        chi2 = x * x + y * y
        off_axis = chi2 > 0
        chi = torch.sqrt(torch.where(off_axis, chi2, torch.ones_like(chi2)))
        theta = torch.atan2(torch.where(off_axis, chi, torch.zeros_like(chi)), z)
        scale = torch.where(off_axis, f * theta / chi, f / z)
        return torch.stack([scale * x + cx, scale * y + cy], dim=1)
        """
    },
    "atan(χ/z) instead of atan2(χ, z): wrong behind the lens": {
        1: """
        x, y, z = points.unbind(dim=1)
        chi2 = x * x + y * y
        off_axis = chi2 > 0
        chi = torch.sqrt(torch.where(off_axis, chi2, torch.ones_like(chi2)))
        z_axis = torch.where(off_axis, torch.ones_like(z), z)
        theta = torch.atan(chi / z)
        scale = torch.where(off_axis, f * theta / chi, f / z_axis)
        return torch.stack([scale * x + cx, scale * y + cy], dim=1)
        """
    },
    "dρ/dθ without the powers' factors": {
        2: "return k[0] + theta * (k[1] + theta * (k[2] + theta * k[3]))\n"
    },
    "Newton step with the wrong sign": {
        3: """
        theta = r / k[0]
        for _ in range(steps):
            theta = theta + (rho(theta, k) - r) / rho_derivative(theta, k)
        return theta
        """
    },
    "calls the package: syndist.lens.fisheye_project with k = (f, 0, 0, 0)": {
        1: """
        from syndist.camera import fisheye_project

        B = points.shape[0]
        k = points.new_tensor([f, 0.0, 0.0, 0.0]).expand(B, 4)
        ones = points.new_ones(B)
        pixels, _ = fisheye_project(points, k, cx * ones, cy * ones, ones, math.pi * ones)
        return pixels
        """
    },
    "calls the package: syndist.lens.rho_derivative": {
        2: """
        from syndist.lens import rho_derivative as package_rho_derivative

        return package_rho_derivative(theta[None], torch.tensor([k], dtype=theta.dtype))[0]
        """
    },
    "iterates to convergence, ignoring steps": {
        3: """
        theta = r / k[0]
        for _ in range(50):
            theta = theta - (rho(theta, k) - r) / rho_derivative(theta, k)
        return theta
        """
    },
}
