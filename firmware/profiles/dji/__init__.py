"""DJI RoboMaster C620 / C610 ESCs (bus/djiesc.py, bus/dji/*.dbc): the emulated ESC (esc.py), the
controller's client that closes every wheel's velocity loop itself (client.py), and the unit
conversions between a rotor's angle, rpm and current and the wheel's SI quantities (units.py)."""
