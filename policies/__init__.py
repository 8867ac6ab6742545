"""policies: low-level point-goal controllers (they never import ofjax or sims)."""
