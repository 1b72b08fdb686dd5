"""What would run on the microcontrollers: the motion controller and motor driver nodes, the model
they compute, their runtime (clocks, scheduler, node base), and the robot config they are built from.

Firmware never imports holocart.sim: it sees the world only through CAN frames and a MotorPort.
"""
