"""pyserial URL handler for ``sim://``: the simulated GRBL head (lvlgpu.hardware.simulated).

pyserial finds ``protocol_<scheme>`` modules in the packages listed in
``serial.protocol_handler_packages``; lvlgpu.hardware.grbl adds this package there.
"""

from lvlgpu.hardware.simulated import SimSerial as Serial

__all__ = ["Serial"]
