"""Sensor interfaces and transports: CAN (python-can), serial (pyserial), codecs, simulated heads."""
