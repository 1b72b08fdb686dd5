"""Everything around the firmware: the physical plant behind the motor ports, the bench that runs a
whole robot through a scenario, the command line, and micro-benchmarks."""
