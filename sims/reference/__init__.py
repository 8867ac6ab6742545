"""Plain NumPy oracles of sims algorithms, written with loops from the modules' docstrings."""
