"""Calibration of a real head or turntable: camera intrinsics, the laser plane and the head axis.

- :mod:`~lvlgpu.calibrate.board`: ``--board`` specs and board detection (chessboard, ChArUco).
- :mod:`~lvlgpu.calibrate.camera`: ``cv2.calibrateCamera``, true RMS reprojection errors, poses.
- :mod:`~lvlgpu.calibrate.laser`: stripe points on the board (with or without a laser-off twin),
  lifted to 3-D, robust plane fit.
- :mod:`~lvlgpu.calibrate.axis`: the rotation axis from a fixed board and a turning head.
- :mod:`~lvlgpu.calibrate.markers`: loose ArUco markers (``--markers``), detection, IPPE poses.
- :mod:`~lvlgpu.calibrate.turntable`: a turntable's (or head's) axis and measured step from
  tracked markers or a board.
- :mod:`~lvlgpu.calibrate.captures`: the captures folder in, calibration and report out.

Everything here is pure (arrays in, arrays out) except captures.py, which reads the folder; the
CLI (lvlgpu.cli.calibrate) writes the outputs. See docs/calibration.md.
"""
