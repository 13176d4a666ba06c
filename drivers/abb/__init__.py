"""ABB IRC5 robots over RWS (RobotWare's web services) and EGM (Externally Guided Motion)."""
