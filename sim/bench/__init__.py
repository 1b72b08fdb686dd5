"""A whole robot through a scenario: nodes, bus and plant wired together, the host that plays the
scenario, expectations, metrics, progress and the report."""
