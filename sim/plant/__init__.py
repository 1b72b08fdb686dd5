"""The physical plant: pymunk chassis, roller-friction contacts, DC motors, encoders, the arena."""
