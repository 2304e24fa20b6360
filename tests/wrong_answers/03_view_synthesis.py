"""Typical wrong answers to exercises/03_view_synthesis.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

_WARP = """
v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
pixels = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, H * W)
points = torch.linalg.inv(K) @ pixels * depth.reshape(B, 1, H * W)
points = T[:, :3, :3] @ points + T[:, :3, 3:]
projected = K @ points
uv = projected[:, :2] / projected[:, 2:].clamp(min=1e-6)
grid = torch.stack([2 * uv[:, 0] / (W - 1) - 1, 2 * uv[:, 1] / (H - 1) - 1], dim=-1)
return F.grid_sample(source, grid.reshape(B, H, W, 2), padding_mode="border", align_corners=True)
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "moves the points with T_s→t, the inverse pose": {
        1: _WARP.replace("points = T[:, :3, :3] @ points + T[:, :3, 3:]",
                         "T = torch.linalg.inv(T)\npoints = T[:, :3, :3] @ points + T[:, :3, 3:]")
    },
    "normalises by W and H (the align_corners=False convention)": {
        1: _WARP.replace("/ (W - 1) - 1", "/ W - 1").replace("/ (H - 1) - 1", "/ H - 1")
    },
    "zero padding instead of the border": {1: _WARP.replace('padding_mode="border"', 'padding_mode="zeros"')},
    "meshgrid's row index taken for u": {1: _WARP.replace("v, u = torch.meshgrid", "u, v = torch.meshgrid")},
    "calls the package: syndist.geometry.view_synthesis through a PinholeCamera": {
        1: """
from syndist.camera import PinholeCamera
from syndist.geometry import view_synthesis

camera = PinholeCamera.from_matrix(K, W, H)
return view_synthesis(source, depth, T, camera)[0]
"""
    },
    "calls the package: syndist.geometry.pose_to_neighbour": {
        2: """
from syndist.geometry import pose_to_neighbour

return pose_to_neighbour(axis_angle, translation, -1)
"""
    },
    "negates ω and t: the inverse only of a pure translation": {
        2: "return pose_from_axis_angle(-axis_angle, -translation)\n"
    },
    "the network's pose, not inverted": {2: "return pose_from_axis_angle(axis_angle, translation)\n"},
}
