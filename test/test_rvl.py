"""The RVL depth codec (compressed_depth_image_transport's ``rvl`` format)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from analytic_room import render_room

from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.io import rvl


# Streams worked out by hand from the format: values as 3-bit groups, lowest first, in nibbles
# with a continuation bit; nibbles fill each little-endian 32-bit word from its top down.
@pytest.mark.parametrize("pixels, stream", [
    # zeros 2, nonzeros 1, delta 5 -> zig-zag 10 = 0b1_010: nibbles 2, 1, 0xA, 1 -> word 0x21A10000
    ([0, 0, 5], "0000a121"),
    # zeros 0, nonzeros 1, delta 7 -> 14: 0, 1, 0xE, 1; zeros 3, nonzeros 1, delta -1 -> 1: 3, 1, 1
    # -> nibbles 0 1 E 1 3 1 1 (and one of padding) -> word 0x01E13110
    ([7, 0, 0, 0, 6], "1031e101"),
])
def test_streams_worked_out_by_hand(pixels, stream):
    assert rvl.encode(np.array(pixels, dtype=np.uint16)).hex() == stream
    np.testing.assert_array_equal(rvl.decode(bytes.fromhex(stream), len(pixels)), pixels)


def test_depth_images_round_trip_exactly():
    """A rendered room in millimetres with holes, edges, the largest 16-bit values and a row of
    zeros at the end: the same pixels back, in fewer bytes than raw."""
    _, depth = render_room(PinholeCamera(50.0, 50.0, 31.5, 23.5, 64, 48), torch.eye(4))
    mm = np.rint(depth.numpy() * 1000).astype(np.uint16)
    rng = np.random.default_rng(0)
    mm[rng.random(mm.shape) < 0.1] = 0
    mm[5, :7] = 65535
    mm[6, 0] = 1
    mm[-1] = 0
    stream = rvl.encode(mm)
    assert len(stream) < mm.nbytes and len(stream) % 4 == 0
    np.testing.assert_array_equal(rvl.decode(stream, mm.size).reshape(mm.shape), mm)
    for special in (np.zeros(100, np.uint16), np.full(100, 65535, np.uint16), np.arange(1, 101, dtype=np.uint16)):
        np.testing.assert_array_equal(rvl.decode(rvl.encode(special), 100), special)


@pytest.mark.parametrize("stream, pixels, match", [
    (rvl.encode(np.arange(1, 41, dtype=np.uint16))[:8], 40, "ends inside its last run"),
    (rvl.encode(np.ones(10, np.uint16)), 20, "ends after 10 of 20 pixels"),
    (rvl.encode(np.ones(10, np.uint16)), 5, "cover 10 pixels, more than the image's 5"),
    (bytes.fromhex("ffffffff" * 2 + "00000000"), 4, "more than 30 bits"),
    (b"", 4, "ends after 0 of 4"),
])
def test_a_stream_that_does_not_fit_its_image_is_refused(stream, pixels, match):
    with pytest.raises(rvl.RvlError, match=match):
        rvl.decode(stream, pixels)
