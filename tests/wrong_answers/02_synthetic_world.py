"""Typical wrong answers to exercises/02_synthetic_world.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

_ROOTS = """
a = (d * d).sum(1)
b = (q * d).sum(1)
c = (q * q).sum(1) - radius**2
disc = b * b - a * c
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "the larger root: where the ray leaves the sphere": {
        1: _ROOTS + """
t = (-b + disc.clamp_min(0).sqrt()) / a
return torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, MISS))
"""
    },
    "assumes unit rays (a = 1)": {
        1: """
b = (q * d).sum(1)
c = (q * q).sum(1) - radius**2
disc = b * b - c
t = -b - disc.clamp_min(0).sqrt()
return torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, MISS))
"""
    },
    "keeps the spheres behind the ray's origin": {
        1: _ROOTS + """
t = (-b - disc.clamp_min(0).sqrt()) / a
return torch.where(disc >= 0, t, torch.full_like(t, MISS))
"""
    },
    "the speed left in km/h": {
        2: """
dt = (float(current["timestamp"]) - float(previous["timestamp"])) * 1e-6
return 0.5 * (float(current["ego_speed"]) + float(previous["ego_speed"])) * dt
"""
    },
    "timestamps read as milliseconds": {
        2: """
dt = (float(current["timestamp"]) - float(previous["timestamp"])) * 1e-3
return 0.5 * (float(current["ego_speed"]) + float(previous["ego_speed"])) / 3.6 * dt
"""
    },
    "calls the package: syndist.losses.displacement_from_speed": {
        2: """
from syndist.losses import displacement_from_speed

seconds = (float(current["timestamp"]) - float(previous["timestamp"])) * 1e-6
speed = 0.5 * (float(current["ego_speed"]) + float(previous["ego_speed"]))
return float(displacement_from_speed(torch.tensor(speed), torch.tensor(seconds)))
"""
    },
    "the current frame's speed only": {
        2: """
dt = (float(current["timestamp"]) - float(previous["timestamp"])) * 1e-6
return float(current["ego_speed"]) / 3.6 * dt
"""
    },
}
