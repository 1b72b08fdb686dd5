"""The motor driver: one per wheel, a velocity loop around the motor's current stage."""
