"""experiments.train: training the PointNav policy and FrontierNet."""
