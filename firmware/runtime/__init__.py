"""What every node runs on: clocks (simulated or real), the fixed-rate scheduler, the real-time host
policy, the node base (frame intake, periodic transmits) and the motor/encoder port."""
