"""The config: typed schemas and value checks, one-line config errors, where the YAML lives."""
