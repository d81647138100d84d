"""Electronic data sheets (EDS, CiA 306) the project ships.

``lsctl-drive.eds`` is the object dictionary of the CiA 402 drive emulator
(:mod:`target.cia402_sim`) and the default dictionary of the ``cia402`` driver: the
CiA 301 communication objects and the CiA 402 objects a drive in cyclic synchronous
torque mode needs, with the tip accelerometer as analog input 1 (0x2205:01).
"""

from pathlib import Path

__all__ = ["DRIVE_EDS"]

#: The drive emulator's EDS file.
DRIVE_EDS = Path(__file__).with_name("lsctl-drive.eds")
