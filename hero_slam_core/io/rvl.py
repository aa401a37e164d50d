"""RVL, the run-length / variable-length depth codec of compressed_depth_image_transport's
``rvl`` format (Wilson, "Fast Lossless Depth Image Compression", 2017), in numpy.

The stream is a sequence of unsigned values, each written as 3-bit groups, lowest first, in
4-bit nibbles whose top bit says another follows; eight nibbles fill a little-endian 32-bit
word from its top nibble down, and the last word is padded with zero nibbles. The values are
runs: the number of zero pixels, the number of non-zero pixels after them, then each of those
as the zig-zag coded difference from the previous non-zero pixel (which starts at 0 and carries
across runs). Everything but finding where each run starts is vectorised: that walk is
sequential by nature (a run's length says where the next begins), one Python step per run.
"""

from __future__ import annotations

import numpy as np

_SHIFTS = np.arange(28, -1, -4, dtype=np.uint32)  # a word's nibbles, first written first
# 30 bits: a run of at most 2^28 pixels (the largest image taken) or a 17-bit zig-zag difference
# fits; a longer value is a corrupt stream (and the values fit int32).
_MAX_NIBBLES = 10


class RvlError(ValueError):
    """Bytes that are not an RVL stream of the size asked for."""


def encode(units: np.ndarray) -> bytes:
    """Unsigned 16-bit pixels (any shape, read in C order) -> the RVL stream."""
    flat = np.ascontiguousarray(units, dtype=np.uint16).reshape(-1)
    if not len(flat):
        return b""
    if len(flat) >= 1 << (3 * _MAX_NIBBLES):
        raise ValueError(f"{len(flat)} pixels: a run that long needs more than {3 * _MAX_NIBBLES} bits")
    nonzero = flat != 0
    # A run starts at the first pixel and wherever a zero follows a non-zero pixel.
    starts = np.concatenate([[0], np.flatnonzero(nonzero[:-1] & ~nonzero[1:]) + 1])
    lengths = np.diff(np.append(starts, len(flat)))
    nonzeros = np.add.reduceat(nonzero.astype(np.int64), starts)
    deltas = np.diff(flat[nonzero].astype(np.int64), prepend=0)
    zigzag = (deltas << 1) ^ (deltas >> 63)
    values = np.empty(2 * len(starts) + len(zigzag), dtype=np.int64)
    headers = 2 * np.arange(len(starts)) + np.concatenate([[0], np.cumsum(nonzeros)[:-1]])
    is_delta = np.ones(len(values), dtype=bool)
    is_delta[headers] = is_delta[headers + 1] = False
    values[headers], values[headers + 1], values[is_delta] = lengths - nonzeros, nonzeros, zigzag
    return _pack(values)


def _pack(values: np.ndarray) -> bytes:
    """Values -> 3-bit groups in nibbles (continuation bit on all but each value's last) -> words."""
    count = np.ones(len(values), dtype=np.int64)
    for group in range(1, _MAX_NIBBLES):
        count += (values >> (3 * group)) > 0
    first = np.cumsum(count) - count
    position = np.arange(int(count.sum())) - np.repeat(first, count)
    repeated = np.repeat(values, count)
    more = position < np.repeat(count - 1, count)
    nibbles = ((repeated >> (3 * position)) & 7) | (more.astype(np.int64) << 3)
    nibbles = np.concatenate([nibbles, np.zeros(-len(nibbles) % 8, dtype=np.int64)]).reshape(-1, 8)
    words = (nibbles.astype(np.uint32) << _SHIFTS).sum(axis=1, dtype=np.uint32)
    return words.astype("<u4").tobytes()


def decode(data: bytes, pixels: int) -> np.ndarray:
    """The RVL stream ``data`` -> (``pixels``,) uint16; an RvlError when it holds too few values,
    runs past ``pixels``, or a value longer than 30 bits."""
    values = _unpack(data)
    headers, index, decoded = [], 0, 0
    while decoded < pixels:
        if index + 1 >= len(values):
            raise RvlError(f"RVL stream ends after {decoded} of {pixels} pixels")
        zeros, nonzeros = int(values[index]), int(values[index + 1])
        headers.append(index)
        index += 2 + nonzeros
        if index > len(values):  # before counting the run: its pixels were never decoded
            raise RvlError(f"RVL stream ends inside its last run, after {decoded + zeros} of {pixels} pixels "
                           f"({index - len(values)} pixel values missing)")
        decoded += zeros + nonzeros
    if decoded > pixels:
        raise RvlError(f"RVL runs cover {decoded} pixels, more than the image's {pixels}")
    headers = np.asarray(headers, dtype=np.int64)
    zeros, nonzeros = values[headers], values[headers + 1]
    is_delta = np.ones(index, dtype=bool)
    is_delta[headers] = is_delta[headers + 1] = False
    zigzag = values[:index][is_delta]
    deltas = ((zigzag >> 1) ^ -(zigzag & 1)).astype(np.int64)  # summed over up to 2^28 pixels
    out = np.zeros(pixels, dtype=np.uint16)
    # Each run's non-zero pixels follow its zeros; their values are the running sum, in 16 bits.
    segment = np.cumsum(zeros + nonzeros) - nonzeros
    before = np.cumsum(nonzeros) - nonzeros
    where = np.repeat(segment - before, nonzeros) + np.arange(len(deltas))
    out[where] = (np.cumsum(deltas) & 0xFFFF).astype(np.uint16)
    return out


def _unpack(data: bytes) -> np.ndarray:
    """Words -> the values their nibbles spell (trailing bytes short of a word are ignored)."""
    # A little-endian word's top nibble is in its last byte: bytes reversed per word, high
    # nibble first, give the nibbles in the order written.
    octets = np.frombuffer(data, dtype=np.uint8, count=len(data) // 4 * 4).reshape(-1, 4)[:, ::-1]
    nibbles = np.empty((len(octets), 8), dtype=np.uint8)
    nibbles[:, 0::2], nibbles[:, 1::2] = octets >> 4, octets & 0xF
    nibbles = nibbles.reshape(-1)
    last = np.flatnonzero(nibbles < 8)  # each value's last nibble
    if not len(last):
        return np.zeros(0, dtype=np.int32)
    first = np.concatenate([[0], last[:-1] + 1])
    count = last - first + 1
    if count.max() > _MAX_NIBBLES:
        raise RvlError(f"RVL value of {count.max()} nibbles: more than 30 bits, not an RVL stream")
    groups = nibbles & 7
    values = groups[first].astype(np.int32)
    # Depth differences take two or three nibbles: the second group is added to every value
    # (masked), the rarer longer ones by index.
    values += (groups[np.minimum(first + 1, len(groups) - 1)].astype(np.int32) << 3) * (count > 1)
    longer = np.flatnonzero(count > 2)
    for group in range(2, int(count.max())):
        values[longer] |= groups[first[longer] + group].astype(np.int32) << (3 * group)
        longer = longer[count[longer] > group + 1]
    return values
