"""Calibration of a real head: camera intrinsics, the laser plane and the head axis.

- :mod:`~lvlgpu.calibrate.board`: ``--board`` specs and board detection (chessboard, ChArUco).
- :mod:`~lvlgpu.calibrate.camera`: ``cv2.calibrateCamera``, true RMS reprojection errors, poses.
- :mod:`~lvlgpu.calibrate.laser`: stripe points on the board, lifted to 3-D, robust plane fit.
- :mod:`~lvlgpu.calibrate.axis`: the rotation axis from a fixed board and a turning head.
- :mod:`~lvlgpu.calibrate.captures`: the captures folder in, calibration and report out.

Everything here is pure (arrays in, arrays out) except captures.py, which reads the folder; the
CLI (lvlgpu.cli.calibrate) writes the outputs. See docs/calibration.md.
"""
