"""experiments: wires sims, ofjax and policies into runs, benchmarks and reports."""
