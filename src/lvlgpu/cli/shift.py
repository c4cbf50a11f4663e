"""Measure the inter-frame shift of consecutive frames: dx, dy, score, reliable per pair.

Given a scan set, pairs are (k, k + 1) with the last frame paired with the first and the
expected shift f_px tan(360 deg / K), searched +- half of it; given images, pairs are consecutive
in the order given (no wrap) and, without --expected, every shift from -W/2 to W/2 is searched,
coarse to fine as for a scan set (an unreliable pair then reports dx 0).
"""

from __future__ import annotations


def add_arguments(parser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="IMAGE|SCANSET",
                        help="two or more images, or one scan set folder")
    parser.add_argument("--json", action="store_true", help="print a JSON list, one object per pair")
    parser.add_argument("--method", choices=("ncc", "sad", "corr"), default="ncc",
                        help="template matching score (default ncc)")
    parser.add_argument("--expected", type=float, default=None, metavar="PX",
                        help="expected shift in pixels (default: a scan set's standard shift; for "
                             "images none: every shift up to half the width is searched, both ways)")
    parser.add_argument("--search", type=int, default=None, metavar="PX",
                        help="search +-PX around the expected shift (default half of it, >= 8; "
                             "for images without --expected, +-PX around 0)")
    parser.add_argument("--coarse", type=int, default=None, metavar="S",
                        help="decimation of the coarse-to-fine search (1: one full-resolution "
                             "search, as the paper; default: the template about 160 px wide)")
    parser.add_argument("--laser-color", choices=("green", "red", "none"), default=None,
                        help="channel to leave out of the grey image (default: the scan set's "
                             "laser; none for images)")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    import numpy as np

    from lvlgpu.errors import InputError
    from lvlgpu.io.images import read_image_rgb
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.shift import (ShiftResult, estimate_shifts, searchable_geometry, shift_grey,
                                          standard_shift)

    paths = [Path(p) for p in args.inputs]
    if len(paths) == 1 and paths[0].is_dir():
        scan = ScanSet(paths[0])
        k_total = len(scan)
        laser = scan.config.laser.color if args.laser_color is None else args.laser_color
        expected = (standard_shift(scan.config.camera.f_px, k_total) if args.expected is None
                    else args.expected)
        frames = np.stack(list(scan.frames()))
        cyclic = True
        f_px = scan.config.camera.f_px
        pairs = [(k, (k + 1) % k_total) for k in range(k_total)]
    else:
        if len(paths) < 2:
            if not paths[0].exists():
                raise InputError("no such scan set folder or image", path=paths[0])
            raise InputError("give two or more images, or one scan set folder", key="IMAGE")
        imgs = [read_image_rgb(p) for p in paths]
        shape = imgs[0].shape
        for p, im in zip(paths, imgs):
            if im.shape != shape:
                raise InputError(f"is {im.shape[1]}x{im.shape[0]} px, the first image is "
                                 f"{shape[1]}x{shape[0]}", path=p)
        frames = np.stack(imgs)
        laser = None if args.laser_color in (None, "none") else args.laser_color
        # no expected shift: every shift up to half the width, both ways (--search alone: +-PX of 0)
        expected = args.expected if args.expected is not None else (None if args.search is None else 0.0)
        cyclic = False
        f_px = None  # images: a plain translation, no rotation correction
        pairs = [(k, k + 1) for k in range(len(paths) - 1)]
    laser = None if laser == "none" else laser
    if cyclic and args.expected is None and args.search is None \
            and searchable_geometry(frames.shape[1:3], expected) is None:
        # a coarse scan: its frames cannot hold the search, so every pair has the standard shift,
        # as in lvlgpu cloud
        logging.getLogger("lvlgpu.shift").warning(
            "frames of %dx%d px are too small to search for the standard shift of %.1f px: every "
            "pair gets the standard shift", frames.shape[2], frames.shape[1], expected)
        n = len(pairs)
        result = ShiftResult(dx=np.full(n, expected), dy=np.zeros(n), score=np.zeros(n),
                             reliable=np.zeros(n, bool), measured_dx=np.full(n, np.nan), psr=np.zeros(n))
    else:
        grey = shift_grey(frames, laser_color=laser)
        result = estimate_shifts(grey, expected_dx=expected, method=args.method, cyclic=cyclic,
                                 search_x=args.search, f_px=f_px, coarse=args.coarse)
    records = result.to_records(pairs)
    if args.json:
        print(json.dumps(records))
    else:
        print("pair        dx       dy    score  reliable")
        for r in records:
            i, j = r["pair"]
            print(f"{i:>4} {j:>4} {r['dx']:8.3f} {r['dy']:8.3f} {r['score']:8.4f}  "
                  f"{'yes' if r['reliable'] else 'no'}")
    return 0
