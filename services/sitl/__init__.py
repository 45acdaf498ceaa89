"""`iarl sitl`: the MAVLink vehicle emulator (see services/sitl/main.py)."""
