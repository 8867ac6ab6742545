"""The simulated VLMs' names, in the order an episode's ``vlm_kind`` indexes them
(``sims.perception`` answers for each). A module of its own without JAX: the `ofjax`
command's parser lists them before anything heavy is imported."""

VLM_KINDS = ("oracle", "semantic", "constant")
