"""holocart's own protocol (bus/holocart.dbc): the emulated driver, the controller's host frames and
its client for holocart drivers."""
