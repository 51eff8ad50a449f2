"""The cache of decoded images (empty-rig images, capture frames): served by content, never stale, bounded."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.errors import ImageError
from pipeline.reconstruct.capture import ImageCache


def _png(path, value, size=(40, 30)):
    img = np.full((size[1], size[0], 3), value, np.uint8)
    img[0, 0] = (value, 0, 255 - value)
    cv2.imwrite(str(path), img)
    return img


def test_same_content_is_decoded_once_and_changed_content_again(tmp_path):
    c = ImageCache()
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    _png(a, 100)
    _png(b, 100)  # another capture's copy of the same empty-rig image
    x = c.read(a, (40, 30))
    y = c.read(b, (40, 30))
    assert (c.misses, c.hits) == (1, 1) and y is x
    assert tuple(x[0, 0]) == (255 - 100, 0, 100)  # RGB (the file is BGR)
    assert not x.flags.writeable  # shared: nobody may draw into it
    _png(a, 150)  # the rig was calibrated again
    z = c.read(a, (40, 30))
    assert c.misses == 2 and int(z[5, 5, 0]) == 150


def test_errors_name_the_file_and_the_cache_stays_bounded(tmp_path):
    c = ImageCache(max_bytes=2 * 40 * 30 * 3)
    p = tmp_path / "v.png"
    _png(p, 10)
    with pytest.raises(ImageError, match=r"v\.png is 40x30 px but its camera in rig.json is 64x48"):
        c.read(p, (64, 48))
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ImageError, match="empty"):
        c.read(tmp_path / "empty.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(ImageError, match="not a readable image"):
        c.read(tmp_path / "bad.png")
    with pytest.raises(ImageError, match="missing"):
        c.read(tmp_path / "none.png")
    for k in range(5):
        _png(tmp_path / f"{k}.png", 20 * k)
        c.read(tmp_path / f"{k}.png")
    assert len(c._items) == 2 and c._bytes <= c.max_bytes


def test_a_frame_put_by_the_capture_is_served_without_decoding_until_its_file_changes(tmp_path):
    c = ImageCache()
    p = tmp_path / "c00_t00.png"
    frame = _png(p, 60)[:, :, ::-1]  # the camera's frame (RGB) that the capture wrote
    c.put(p, frame)
    x = c.read(p, (40, 30))
    assert (c.hits, c.misses) == (1, 0)
    assert np.array_equal(x, frame) and not x.flags.writeable
    frame[0, 0] = 0  # the capture's own array may be reused: the cache holds a copy
    assert tuple(x[0, 0]) == (255 - 60, 0, 60)
    _png(p, 61)  # overwritten (a capture retaken): decoded again, never the old frame
    assert int(c.read(p)[5, 5, 0]) == 61 and c.misses == 1
    with pytest.raises(ValueError, match=r"c00_t00\.png must be \(h, w, 3\) uint8 RGB"):
        c.put(p, np.zeros((30, 40), np.float32))
    c.clear()
    c.read(p)
    assert c.misses == 2
