"""MAVLink pieces shared by the real-drone actor (MAVSDK) and the vehicle emulator (`iarl sitl`).

No process logic here: PX4's flight-mode encoding and RC calibration (`px4`), the conversions between the
simulation's frame and MAVLink's NED/FRD frames (`frames`), the companion camera's depth message (`depth`),
and the emulated PX4-like vehicle itself (`vehicle`), which speaks MAVLink through pymavlink.
"""
