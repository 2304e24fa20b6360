"""Typical wrong answers to exercises/00_introduction.py.

tests/test_exercises.py checks that the exercise rejects each of them.
"""

WRONG_ANSWERS = {
    # description -> {block number (1 = the first ### BEGIN/END SOLUTION block in the file): replacement code}
    "sine instead of cosine": {1: "return distance * torch.sin(theta)\n"},
    "divides by the cosine (depth to distance, the wrong way round)": {1: "return distance / torch.cos(theta)\n"},
    "half the fisheye's 190° field of view": {2: "depth_breaks_down_from_degrees = 95.0\n"},
    "only straight backwards": {2: "depth_breaks_down_from_degrees = 180.0\n"},
    "the right angle, in radians": {2: "import math\n\ndepth_breaks_down_from_degrees = math.pi / 2\n"},
}
