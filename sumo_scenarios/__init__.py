"""Built-in SUMO scenarios: one folder each, with plain SUMO inputs and a ``scenario.toml``."""
