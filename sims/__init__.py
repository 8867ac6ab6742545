"""sims: the batched MJX world, its sensors, ObjectNav episodes and habitat-identical metrics."""
