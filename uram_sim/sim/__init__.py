"""Physics and sensing: the MuJoCo scene, the quadrotor, its controller and depth camera."""

import os

# MuJoCo picks its GL backend when it is first imported; headless machines need EGL or
# OSMesa (unset, it tries GLFW and fails). A user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")
