"""A frozen tile costs what it compressed to: the memory of a long flight's canvas and keyframe submaps."""
from __future__ import annotations

import tracemalloc

import numpy as np

from stages.mosaic.canvas import TiledCanvas, warm_up


def test_frozen_tiles_hold_no_more_memory_than_their_compressed_bytes():
    ramp = np.tile(np.linspace(1, 50, 256, dtype=np.float32), (256, 1))
    img = np.full((256, 256, 3), 90, np.uint8)
    img[::7] = 200  # something to compress, at a fraction of the raw 256 x 256 x 5 bytes
    warm_up()  # numba's kernels are loaded at the first paste, as the mosaic stage does when it starts
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        canvases = []
        for _ in range(8):
            c = TiledCanvas(3, 256)
            c.add(0, 0, img, ramp)
            c.freeze()
            canvases.append(c)
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    packed = sum(c.memory_bytes() for c in canvases)
    assert all(len(c.frozen) == 1 and not c.acc for c in canvases)
    assert packed < 8 * 256 * 256 * 5 / 10, packed  # it compresses ...
    assert held < packed + 8 * 4096, (held, packed)  # ... and keeps no worst-case buffer (was ~327 KB a tile)
