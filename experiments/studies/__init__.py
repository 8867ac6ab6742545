"""experiments.studies: what is read from runs: reports, statistics, plots and tables, prompt studies, episode videos, world pictures and statistics, calibration targets."""
