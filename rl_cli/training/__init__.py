"""One training run: the builder (the only place that builds from config), the loop, envs, evaluation episodes,
threads, signals, RNG, video."""
