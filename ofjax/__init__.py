"""ofjax: OpenFrontier zero-shot object-goal navigation as pure, batched JAX programs.

The method never imports the simulator: it sees RGB-D, a camera pose and intrinsics, as on a robot.
"""
