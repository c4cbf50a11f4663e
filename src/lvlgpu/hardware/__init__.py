"""Scanner hardware: the rotary head over GRBL 1.1, cameras, and their simulated stand-ins.

- :mod:`lvlgpu.hardware.grbl`: reply parsing (pure functions) and :class:`GrblHead`, the driver.
- :mod:`lvlgpu.hardware.camera`: :func:`open_camera` for OpenCV devices, ``replay:DIR`` and ``sim:``.
- :mod:`lvlgpu.hardware.simulated`: a GRBL 1.1 look-alike behind the pyserial URL ``sim://``
  (served by :mod:`lvlgpu.hardware.protocol_sim`).
- :mod:`lvlgpu.hardware.acquire`: the acquisition loop behind ``lvlgpu acquire``.

Submodules are imported on use, so importing this package costs nothing.
"""
