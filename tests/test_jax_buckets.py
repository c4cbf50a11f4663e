"""jax's level images and histograms on bucketed shapes (lvlgpu.levels.jax_slabs): bit-identical
to numpy's, and a cloud of another size within the bucket, or another slab, compiles nothing."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import installed_backends
from lvlgpu.backend import size_bucket

pytestmark = pytest.mark.skipif("jax" not in installed_backends(), reason="jax is not installed")


def _cloud(n: int, seed: int, size=(6.0, 4.0)):
    """A noisy box room's walls and floor, n points, colours, NaN rows among them."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([0, 0, 0], [size[0], size[1], 2.7], (n, 3))
    face = rng.integers(0, 5, n)
    p[face == 0, 0] = 0.0
    p[face == 1, 0] = size[0]
    p[face == 2, 1] = 0.0
    p[face == 3, 1] = size[1]
    p[face == 4, 2] = 0.0
    p += rng.normal(0, 0.005, p.shape)
    p[::997] = np.nan
    return p, rng.integers(0, 256, (n, 3), dtype=np.uint8)


def _compiles():
    import jax.monitoring

    events = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: events.append(event) if "backend_compile" in event else None)
    return events


def test_size_buckets():
    assert [size_bucket(n) for n in (1, 1024, 1025, 1280, 1281, 2048, 2049)] == [1024, 1024, 1280, 1280, 1536, 2048,
                                                                                   2560]
    for n in range(1, 200_000, 997):
        b = size_bucket(n)
        assert n <= b <= max(1024, 1.25 * n)
    assert size_bucket(3000, 256, per_octave=1) == 4096


@pytest.mark.parametrize("rotation", [None, (7.0, -2.0)])
def test_images_and_levels_equal_numpy_bit_for_bit(rotation):
    from lvlgpu.levels import LevelledCloud, find_levels, level_image

    pts, cols = _cloud(30_001, 1)
    rot = {} if rotation is None else {"rotation_deg": rotation}
    ref = LevelledCloud(pts, cols, **rot)
    got = LevelledCloud(pts, cols, backend="jax", **rot)
    for axis, level in (("x", 0.0), ("y", 4.0), ("z", 0.0), ("z", 1.3)):
        kw = dict(axis=axis, level_m=level, thickness_m=0.04, qd_m=0.05)
        a, b = ref.image(**kw), got.image(**kw)
        for name in ("depth", "color", "count"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=(axis, level, name))
        assert (a.origin_m, a.points) == (b.origin_m, b.points)
        np.testing.assert_array_equal(ref.slab(axis, level, 0.04), got.slab(axis, level, 0.04))
        one = level_image(pts, cols, backend="jax", **kw, **rot)  # the single-image path: the same
        np.testing.assert_array_equal(one.depth, a.depth)
        lv_ref = find_levels(pts, axis=axis, coordinate=ref.coordinate(axis), **rot)
        lv_got = find_levels(pts, axis=axis, backend="jax", coordinate=got.coordinate(axis), **rot)
        assert [(x.level_m, x.points) for x in lv_ref] == [(x.level_m, x.points) for x in lv_got]


def test_another_cloud_and_other_slabs_compile_nothing():
    """The second cloud has another size in the same bucket, other levels and other image sizes
    (a slab's own rows would give each a shape of its own)."""
    from lvlgpu.levels import LevelledCloud, find_levels

    events = _compiles()

    def run(n, seed, levels, size):
        pts, cols = _cloud(n, seed, size)
        cloud = LevelledCloud(pts, cols, backend="jax")
        find_levels(pts, axis="z", backend="jax", coordinate=cloud.coordinate("z"))
        for level in levels:
            cloud.image(axis="z", level_m=level, thickness_m=0.04, qd_m=0.05)
            cloud.slab("z", level, 0.04)

    run(40_000, 2, (0.0, 0.5), (6.0, 4.0))
    first = len(events)
    run(37_000, 3, (0.02, 0.9, 1.7, 2.2), (5.5, 3.8))  # images of 111 x 77 cells, not 121 x 81
    assert first > 0 and len(events) == first
