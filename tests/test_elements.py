"""Elements: labels vs scikit-image, eq. 7 boundary, holes, perimeter, thin parts, plane fits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from skimage import measure, morphology
from scipy import ndimage

from lvlgpu.planes.elements import (
    cell_edge_count, eq7_boundary, fill_holes, filter_elements, hole_labels, label_elements,
    measure_elements, remove_thin_parts)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.2, 0.7))
def test_labels_match_skimage_up_to_relabelling(seed, p):
    m = np.random.default_rng(seed).random((23, 31)) < p
    ours, n = label_elements(m)
    ref = measure.label(m, connectivity=2)
    assert ours.dtype == np.int32 and n == ref.max()
    assert set(np.unique(ours)) == set(range(n + 1))  # consecutive ids
    pairs = set(zip(ours.ravel().tolist(), ref.ravel().tolist()))
    assert len(pairs) == n + 1  # a bijection between the two labellings


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_filled_area_and_holes_match_skimage(seed):
    m = np.random.default_rng(seed).random((20, 20)) < 0.6
    labels, n = label_elements(m)
    for e in measure_elements(labels, qd_m=1.0):
        props = measure.regionprops((e.mask).astype(np.uint8))[0]
        # skimage's area_filled floods 8-connected background; holes here are 4-connected (the
        # dual of 8-connected elements), as scipy's default structure floods
        assert e.total_area_m2 == ndimage.binary_fill_holes(e.mask).sum()
        assert e.cells == props.area
        # holes: 4-connected background not reaching the bbox border; Euler number (8-conn) = 1 - holes
        assert e.holes == 1 - measure.euler_number(e.mask, connectivity=2)
        assert np.array_equal(fill_holes(e.mask), ndimage.binary_fill_holes(e.mask))


def test_hand_checked_rectangle_with_hole_and_notch():
    m = np.zeros((8, 10), bool)
    m[1:7, 1:9] = True          # 6 x 8 = 48 cells
    m[2:4, 2:4] = False         # a 2x2 hole
    m[5:7, 6:8] = False         # a notch open to the outline: not a hole
    labels, n = label_elements(m)
    (e,) = measure_elements(labels, qd_m=0.5)
    assert n == 1 and e.cells == 48 - 4 - 4 and e.holes == 1
    assert e.area_m2 == pytest.approx(40 * 0.25)
    assert e.total_area_m2 == pytest.approx(44 * 0.25)
    # outline 2*(6+8) + notch sides 2*2 = 32 edges, hole 8 edges
    assert cell_edge_count(e.mask) == 40 and e.perimeter_m == pytest.approx(20.0)


def test_eq7_boundary_is_mask_minus_erosion():
    m = np.zeros((7, 7), bool)
    m[1:6, 1:6] = True
    b = eq7_boundary(m)
    ref = m & ~ndimage.binary_erosion(m, morphology.disk(1))
    assert np.array_equal(b, ref) and b.sum() == 16


def test_thin_strip_does_not_close_a_door_notch():
    # a wall 20 x 12 cells with a door notch at the bottom; the floor crosses the slab as a
    # 1-cell line along the bottom row, closing the notch
    m = np.zeros((14, 22), bool)
    m[1:13, 1:21] = True
    m[6:13, 8:12] = False       # the door, open to the bottom
    raw = m.copy()
    raw[12, :] = True           # the floor strip (1 px), and a perpendicular wall whose line
    raw[:, 20] = True           # runs past the wall's edge
    assert hole_labels(raw)[1] == 1  # without the filter the door became a hole
    clean = remove_thin_parts(raw, min_width_px=2)
    assert np.array_equal(clean, m)
    (e,) = measure_elements(label_elements(clean)[0], qd_m=0.05)
    assert e.holes == 0 and e.cells == 20 * 12 - 7 * 4


def test_plane_fit_and_filter():
    rng = np.random.default_rng(0)
    labels = np.zeros((10, 10), np.int32)
    labels[:5] = 1
    labels[6:, :2] = 2
    n = 4000
    cells = np.stack([rng.integers(0, 10, n), rng.integers(0, 10, n)], 1)
    normal = np.array([0.6, 0.0, 0.8])
    uv = rng.normal(size=(n, 2))
    pts = uv[:, :1] * np.array([0.8, 0, -0.6]) + uv[:, 1:] * np.array([0, 1.0, 0]) + 2.0 * normal
    pts += rng.normal(scale=0.002, size=(n, 1)) * normal
    cols = np.tile(np.array([[10, 20, 30]], np.uint8), (n, 1))
    e1, e2 = measure_elements(labels, qd_m=0.1, point_cells=cells, points=pts, colors=cols)
    in1 = labels[cells[:, 0], cells[:, 1]] == 1
    assert e1.points == in1.sum()
    assert abs(abs(e1.normal @ normal) - 1) < 1e-4
    assert np.sign(e1.normal @ normal) * e1.offset_m == pytest.approx(2.0, abs=1e-3)
    assert e1.rms_m == pytest.approx(0.002, rel=0.1)
    assert np.allclose(e1.color, [10, 20, 30]) and np.allclose(e1.centroid_m, pts[in1].mean(0))
    assert [e.label for e in filter_elements([e1, e2], min_area_m2=0.1)] == [1]
    assert filter_elements([e1, e2], min_area_m2=0.0, max_rms_m=1e-4) == []


# --- scan-line gaps and pin-holes (rotary-scanner clouds) -------------------------------------

from lvlgpu.planes.elements import close_scan_gaps, fill_small_holes, scan_gap_px  # noqa: E402


def _striped(h=40, w=30, every=3):
    """A 40 x 30 surface scanned by lines every ``every`` rows (gaps of every-1 cells)."""
    m = np.zeros((h + 10, w + 10), bool)
    m[5:5 + h:every, 5:5 + w] = True
    return m


def test_scan_gaps_are_measured_and_filled_exactly():
    m = _striped(every=3)
    assert scan_gap_px(m, axis=0, max_gap_px=5) == 2
    assert scan_gap_px(m, axis=1, max_gap_px=5) == 0
    closed = close_scan_gaps(m, max_gap_px=5)
    rows = np.nonzero(m.any(1))[0]
    expect = np.zeros_like(m)
    expect[rows[0]:rows[-1] + 1, 5:35] = True
    np.testing.assert_array_equal(closed, expect)  # filled between lines, nothing grows outwards


def test_dense_masks_windows_and_wide_gaps_are_left_alone():
    dense = np.zeros((30, 30), bool)
    dense[5:25, 5:25] = True
    dense[10:16, 10:18] = False  # a window: 6 rows, 8 columns
    np.testing.assert_array_equal(close_scan_gaps(dense, max_gap_px=5), dense)
    wide = _striped(every=8)  # gaps of 7 > max 5: not scan lines at this cell size
    np.testing.assert_array_equal(close_scan_gaps(wide, max_gap_px=5), wide)


def test_small_holes_are_filled_large_kept():
    m = np.zeros((30, 30), bool)
    m[2:28, 2:28] = True
    m[5, 5] = False                   # 1-cell pin-hole
    m[10:13, 20:22] = False           # 6 cells
    m[15:25, 5:15] = False            # 100 cells: a window
    out = fill_small_holes(m, max_cells=6)
    assert out[5, 5] and out[10:13, 20:22].all()
    assert not out[15:25, 5:15].any()
    np.testing.assert_array_equal(fill_small_holes(m, max_cells=0), m)


from lvlgpu.planes.elements import bound_by_line, close_runs  # noqa: E402


def test_an_element_ends_on_the_line_where_its_neighbour_cuts_it():
    """Hand-checked columns: a line at row 9.6 (the neighbour's plane) and an element below it.
    Cells whose centres lie before the line (row 9's centre 9.5 < 9.6) fill up to it, so the end
    lands on the cell edge nearest the line (10); cells past it (the neighbour's own strip) go."""
    m = np.zeros((24, 6), bool)
    m[1:8, 1] = True      # ends at row 7: rows 8 and 9 fill (2 cells <= 5)
    m[1:4, 2] = True      # ends at row 3: rows 4..9 are 6 cells > 5, left open
    m[1:12, 3] = True     # reaches past the line by 2 cells: rows 10, 11 go
    m[1:21, 4] = True     # 11 cells past the line (> 5): a T junction, left as it is
    m[1:5, 5] = True      # ends at row 4: rows 5..9 are exactly 5 cells, filled
    out = bound_by_line(m, np.full(6, 9.6), max_gap_px=5)
    expect = m.copy()
    expect[1:10, 1] = True
    expect[10:12, 3] = False
    expect[1:10, 5] = True
    np.testing.assert_array_equal(out, expect)
    assert not out[:, 0].any()  # an empty column stays empty
    # the line at 9.4 instead: row 9's centre is past it, so the end lands on edge 9
    out = bound_by_line(m, np.full(6, 9.4), max_gap_px=5)
    assert out[1:9, 1].all() and not out[9:, 1].any() and not out[9:, 3].any()


def test_an_element_beyond_the_line_and_a_slanted_line():
    """The element on the line's high side (rows grow away from it), and a line whose row
    changes from column to column (a neighbour at an angle)."""
    m = np.zeros((20, 4), bool)
    m[12:19, :] = True
    m[8, 1] = True  # one cell of the neighbour's strip past the line
    edge = np.array([9.6, 10.6, 11.6, 12.4])
    out = bound_by_line(m, edge, max_gap_px=5)
    expect = np.zeros_like(m)
    for c, first in enumerate((10, 11, 12, 12)):  # the first row whose centre lies past the edge's row
        expect[first:19, c] = True
    np.testing.assert_array_equal(out, expect)
    # max_gap_px 2: column 0's two cells still fill; column 1's strip cell, 2.1 cells past the
    # line, is now farther than the limit, so that column continues past the neighbour
    out = bound_by_line(m, edge, max_gap_px=2)
    expect = m.copy()
    expect[10:12, 0] = True
    np.testing.assert_array_equal(out, expect)


def test_bound_by_line_checks_the_edge_shape():
    from lvlgpu.errors import InputError

    with pytest.raises(InputError, match="edge"):
        bound_by_line(np.ones((4, 5), bool), np.zeros(4), max_gap_px=2)


def test_close_runs_fills_short_runs_between_cells_both_ways():
    m = np.zeros((8, 12), bool)
    m[1, [0, 3, 9]] = True     # runs of 2 (filled) and 5 (> 3, open) along row 1
    m[[3, 7], 5] = True        # a run of 3 down column 5: filled
    m[5, 10] = True            # alone: nothing to close against
    out = close_runs(m, max_gap_px=3)
    expect = m.copy()
    expect[1, 1:3] = True
    expect[4:7, 5] = True
    np.testing.assert_array_equal(out, expect)


def test_gaps_between_adjacent_frames_close_up_to_the_cap():
    """A rotary scan's lines (columns 2, 5, 12, 30, 33 here, frames 7, 8, 9, 10, 20): the runs
    between adjacent frames fill whatever their length up to the cap (2 -> 10 cells, 6 and 17
    long), the one between frames 10 and 20 only by run length (2 cells: fills; at 7 it would
    not), and nothing grows past the lines; without frames only runs <= max_gap fill."""
    from lvlgpu.planes.elements import close_scan_gaps

    m = np.zeros((8, 40), bool)
    cols, frames = [2, 5, 12, 30, 33], [7, 8, 9, 10, 20]
    lo = np.full(m.shape, -1)
    for c, f in zip(cols, frames):
        m[1:7, c] = True
        lo[1:7, c] = f
    out = close_scan_gaps(m, max_gap_px=3, every_run=True, frames=(lo, lo.copy()), line_cap_px=17)
    assert out[1:7, 2:34].all() and not out[:, :2].any() and not out[:, 34:].any()
    assert not out[0].any() and not out[7].any()
    capped = close_scan_gaps(m, max_gap_px=3, every_run=True, frames=(lo, lo.copy()), line_cap_px=16)
    assert capped[1:7, 2:13].all() and not capped[1:7, 13:30].any()  # 17 > 16: left open
    lo2 = lo.copy()
    lo2[:, 33] = 30  # frames 10 and 30 with a run of 2: fills by run length
    m2 = m.copy()
    m2[:, 33] = False
    m2[1:7, 37] = True
    lo2[1:7, 37] = 30
    far = close_scan_gaps(m2, max_gap_px=3, every_run=True, frames=(lo2, lo2.copy()), line_cap_px=17)
    assert not far[1:7, 31:37].any()  # 6 cells between frames 10 and 30: not neighbours, > max_gap
    plain = close_scan_gaps(m, max_gap_px=3, every_run=True)
    assert plain[1:7, 2:6].all() and not plain[1:7, 6:12].any()


def test_bound_by_line_reaches_within_twice_the_last_spacing():
    """With ``held`` (the cells holding points) an element's end fills to the line only up to
    twice its last two lines' spacing there: lines at rows 10 and 14 (spacing 4), the line at
    row 22: a gap of 7 cells fills (<= 8), at row 24 (9 cells) it does not; the cap still binds."""
    from lvlgpu.planes.elements import bound_by_line

    held = np.zeros((30, 6), bool)
    held[[10, 14], :] = True
    mask = np.zeros_like(held)
    mask[10:15, :] = True
    near = bound_by_line(mask, np.full(6, 22.0), max_gap_px=3, fill_px=20, held=held)
    assert near[10:22].all() and not near[22:].any()
    far = bound_by_line(mask, np.full(6, 24.0), max_gap_px=3, fill_px=20, held=held)
    assert np.array_equal(far, mask)
    capped = bound_by_line(mask, np.full(6, 22.0), max_gap_px=3, fill_px=6, held=held)
    assert np.array_equal(capped, mask)
