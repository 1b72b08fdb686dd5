"""ODrive CAN Simple (bus/odrive/, ODrive's own DBCs): the emulated ODrive axis (driver.py) and the
controller's client for real or emulated ODrives (client.py); units.py converts between the
wheel's SI quantities and what an axis counts in."""
