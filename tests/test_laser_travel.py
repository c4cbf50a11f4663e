"""Issue 30's flatness: which rows' width limit allows for the stripe's travel across the row.

A row's travel (``_row_travel``) widens its width limit. It must come from a straight slant
(both neighbours move alike), not from a jump: on the simulated table the stripe's column jumps
between rows where it crosses the markers' black cells or passes onto the object, and rows let
through on such a jump lay 0.43 mm RMS off the table (the others 0.062 mm).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lvlgpu.rangefinder.laser import _row_travel, detect_laser

sys.path.insert(0, str(Path(__file__).parent))
from test_turntable_stripes import _line_frame  # noqa: E402


def test_travel_of_a_slant_a_bend_and_a_lone_row():
    u = np.array([[10.0, 12.5, 15.0, 17.5, 20.0, 32.0, np.nan, 40.0, np.nan, 50.0, 52.5]],
                 np.float32)
    t = np.asarray(_row_travel(np, u, 1.0))[0]
    # a straight slant: the larger neighbour move (here both 2.5)
    np.testing.assert_allclose(t[1:4], 2.5)
    # a bend (2.5 above, 12 below): the smaller; a row with a missing neighbour: none
    assert t[4] == 2.5
    assert t[0] == 0 and t[5] == 0 and t[7] == 0 and t[9] == 0 and t[10] == 0
    # sampled rows: per image row
    np.testing.assert_allclose(np.asarray(_row_travel(np, u, 2.0))[0, 1:4], 1.25)


def test_slanted_stripe_kept_with_travel_from_both_sides():
    """A stripe slanted 2.5 px a row is kept row by row, on the truth (its rows' runs are wider
    than twice the upright stripe's), except the first and last rows (one neighbour)."""
    def upright(v):
        return 60.0 + 0.3 * np.sin(v / 7.0)

    def slanted(v):
        return 20.0 + 2.5 * v

    frames = np.stack([_line_frame(120, 640, upright)] * 3 + [_line_frame(120, 640, slanted)])
    line = detect_laser(frames, color="green")
    u = np.asarray(line.u)[3]
    rows = np.arange(3, 117)
    assert np.isfinite(u[rows]).all()
    assert np.abs(u[rows] - slanted(rows.astype(np.float64))).max() < 0.3
