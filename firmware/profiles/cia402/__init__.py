"""CANopen CiA 402 drives: the emulated drive (driver.py, on canopen.LocalNode) and the controller's master (client.py)."""
