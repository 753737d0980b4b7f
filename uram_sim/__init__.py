"""uram-sim: a physics-simulated drone gym for active 3D radio-map reconstruction."""

import os

# MuJoCo picks its GL backend when it is first imported, and headless machines need EGL
# or OSMesa (unset, it tries GLFW and fails). Setting it here, in the top package, puts
# it before any of our modules imports mujoco. A user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
