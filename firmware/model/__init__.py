"""The robot model the firmware computes: kinematics (IK, FK, limits, pose) and rigid-body dynamics."""
