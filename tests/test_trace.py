"""Boundary tracers against OpenCV's findContours (Suzuki-Abe) and hand-checked shapes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lvlgpu.planes.elements import hole_labels, label_elements
from lvlgpu.planes.trace import DIRECTIONS, ring_area, trace_cell_edges, trace_pixels


def _same_cycle(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to the starting point and the direction of travel."""
    if len(a) != len(b):
        return False
    for seq in (b, b[::-1]):
        for k in range(len(seq)):
            if np.array_equal(a, np.roll(seq, -k, axis=0)):
                return True
    return False


@st.composite
def blobs(draw):
    """Random blobs with holes: a random mask, smoothed a little, with a zero frame."""
    h = draw(st.integers(6, 18))
    w = draw(st.integers(6, 18))
    seed = draw(st.integers(0, 2**31 - 1))
    p = draw(st.floats(0.35, 0.75))
    rng = np.random.default_rng(seed)
    m = rng.random((h, w)) < p
    if draw(st.booleans()):
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((2, 2), np.uint8)).astype(bool)
    return np.pad(m, 1)


def _cv_contours(mask):
    contours, hier = cv2.findContours(mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hier is None:
        return [], []
    outer = [c[:, 0, ::-1] for c, hh in zip(contours, hier[0]) if hh[3] < 0]
    holes = [c[:, 0, ::-1] for c, hh in zip(contours, hier[0]) if hh[3] >= 0]
    return outer, holes


@settings(max_examples=150, deadline=None)
@given(blobs())
def test_pixel_tracer_matches_findcontours(mask):
    labels, n = label_elements(mask)
    cv_outer, cv_holes = _cv_contours(mask)
    ours_outer, ours_holes = [], []
    for k in range(1, n + 1):
        bounds = trace_pixels(labels == k)
        ours_outer.append(bounds[0].pixels)
        ours_holes.extend(b.pixels for b in bounds[1:])
        for b in bounds:  # the stored direction codes lead from each pixel to the next
            if len(b.pixels) > 1:
                steps = np.roll(b.pixels, -1, axis=0) - b.pixels
                assert np.array_equal(steps, DIRECTIONS[b.codes])
    assert len(ours_outer) == len(cv_outer) and len(ours_holes) == len(cv_holes)
    for group_ours, group_cv in ((ours_outer, cv_outer), (ours_holes, cv_holes)):
        unmatched = list(group_cv)
        for ring in group_ours:
            hit = next(i for i, c in enumerate(unmatched) if _same_cycle(ring, c))
            unmatched.pop(hit)


@settings(max_examples=150, deadline=None)
@given(blobs())
def test_cell_edge_rings_match_findcontours_and_area(mask):
    labels, n = label_elements(mask)
    cv_outer, cv_holes = _cv_contours(mask)
    n_holes = 0
    for k in range(1, n + 1):
        elem = labels == k
        rings = trace_cell_edges(elem)
        areas = [ring_area(r) for r in rings]
        assert areas[0] > 0 and all(a < 0 for a in areas[1:])
        assert sum(areas) == elem.sum()  # polygon area = cell count
        assert len(rings) - 1 == hole_labels(elem)[1]
        n_holes += len(rings) - 1
        # every vertex is a corner of a boundary cell; unsimplified rings have unit steps
        full = trace_cell_edges(elem, drop_collinear=False)
        for r in full:
            assert np.all(np.abs(np.roll(r, -1, axis=0) - r).sum(axis=1) == 1)
    assert n == len(cv_outer) and n_holes == len(cv_holes)


def test_one_pixel_and_spur():
    m = np.zeros((5, 5), bool)
    m[2, 2] = True
    (b,) = trace_pixels(m)
    assert b.pixels.tolist() == [[2, 2]] and b.codes.tolist() == [-1]
    assert trace_cell_edges(m)[0].tolist() == [[2, 2], [3, 2], [3, 3], [2, 3]]
    m[2, 3] = m[2, 4] = True  # a 3-pixel spur: traced out and back
    (b,) = trace_pixels(m)
    assert b.pixels.tolist() == [[2, 2], [2, 3], [2, 4], [2, 3]]
    assert b.codes.tolist() == [0, 0, 4, 4]


def test_diagonal_cells_form_one_ring():
    m = np.zeros((4, 4), bool)
    m[0, 0] = m[1, 1] = True
    (ring,) = trace_cell_edges(m)
    assert ring_area(ring) == 2
    assert ring.tolist() == [[0, 0], [1, 0], [1, 1], [2, 1], [2, 2], [1, 2], [1, 1], [0, 1]]


def test_square_with_hole_hand_checked():
    m = np.zeros((6, 6), bool)
    m[1:5, 1:5] = True
    m[2:4, 2:4] = False
    outer, hole = trace_cell_edges(m)
    assert outer.tolist() == [[1, 1], [5, 1], [5, 5], [1, 5]]
    assert hole.tolist() == [[2, 2], [2, 4], [4, 4], [4, 2]]
    assert ring_area(outer) == 16 and ring_area(hole) == -4
    b = trace_pixels(m)
    assert [x.hole for x in b] == [False, True] and len(b[0].pixels) == 12 and len(b[1].pixels) == 8


def test_two_elements_is_an_error():
    m = np.zeros((4, 6), bool)
    m[1, 1] = m[1, 4] = True
    with pytest.raises(ValueError, match="mask"):
        trace_cell_edges(m)
