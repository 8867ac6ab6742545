"""experiments.bench: benchmarks and profiles (each a script: python -m experiments.bench.NAME), the step-cost model and a loopback chat-completions server."""
