"""Physics and sensing: the MuJoCo scene, the quadrotor, its controller and depth camera."""
