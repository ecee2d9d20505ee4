"""The simulated rig: ball physics, rendered camera, robot dynamics."""
