"""OpenFrontier outside the simulator: ``navigator`` (one robot, one frame at a time) and
``replay`` (a recorded RGB-D + pose sequence through it). Imports ofjax and policies, never
sims or experiments."""
