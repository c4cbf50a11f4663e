"""Polygons: edge rings keep the element's area; strips per the paper; mapping onto the plane."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lvlgpu.planes.elements import label_elements
from lvlgpu.planes.polygons import edge_mesh, simplify_rings, strip_mesh, triangle_areas_2d


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_edge_mesh_area_equals_cell_count(seed):
    m = np.random.default_rng(seed).random((16, 16)) < 0.7
    labels, n = label_elements(m)
    for k in range(1, n + 1):
        elem = labels == k
        mesh = edge_mesh(elem, simplify=False)
        assert mesh.area == pytest.approx(elem.sum())
        assert np.all(triangle_areas_2d(mesh.vertices, mesh.triangles) >= -1e-12)
        simp = edge_mesh(elem)
        assert abs(simp.area - elem.sum()) <= 0.01 * elem.sum() + 1e-9


def test_rectangle_with_hole_hand_checked():
    m = np.zeros((10, 12), bool)
    m[1:9, 1:11] = True
    m[3:6, 4:8] = False
    mesh = edge_mesh(m)
    assert mesh.area == 80 - 12 and len(mesh.vertices) == 8 and len(mesh.triangles) == 8


def test_strips_paper_method():
    m = np.zeros((6, 6), bool)
    m[1:5, 1:5] = True
    m[0, 3] = True            # extends column 3's run to rows 0-4
    m[5, 0] = True            # a run one cell long: skipped
    s = strip_mesh(m, strip_px=1)
    assert s.area == 17 and len(s.triangles) == 8
    s2 = strip_mesh(m, strip_px=2)
    # strips [0,2) [2,4) [4,6) are filled where half their cells are: rows 1-5, 0-4, 1-4
    assert s2.area == 2 * 5 + 2 * 5 + 2 * 4 and len(s2.triangles) == 6


def test_simplify_keeps_area_within_one_percent():
    yy, xx = np.mgrid[:80, :80]
    disc = (xx - 40) ** 2 + (yy - 40) ** 2 < 35 ** 2
    from lvlgpu.planes.trace import ring_area, trace_cell_edges

    rings = trace_cell_edges(disc)
    simple = simplify_rings(rings)
    a0, a1 = sum(ring_area(r) for r in rings), sum(ring_area(r) for r in simple)
    assert abs(a1 - a0) < 0.01 * a0 and len(simple[0]) < len(rings[0]) / 2
