"""``hero-slam info BAG``: what ``ros2 bag info`` prints, for installs without ros2cli.

A pip install has no ``ros2`` command (ros2cli and rosbag2 are not wheels), so a user who was
handed a bag, or wants to check a converted one before replaying it, reads its summary here:
files and size, storage, duration and the first and last stamps, and per topic its type,
message count, serialization format and offered QoS (what the replay node publishes with),
then the bag's custom metadata. The layout follows ``ros2 bag info``'s so the two read alike.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

from ..timestamps import NS_PER_S
from .sequence import bag_metadata, open_bag

_LABEL = 19  # width of ros2 bag info's labels ("Topic information: ")


def _stamp(ns: int) -> str:
    utc = datetime.fromtimestamp(ns // NS_PER_S, tz=timezone.utc)
    return f"{utc:%b %d %Y %H:%M:%S}.{ns % NS_PER_S:09d} ({ns // NS_PER_S}.{ns % NS_PER_S:09d})"


def _size(num_bytes: int) -> str:
    if num_bytes < 1024:
        return f"{num_bytes} B"
    size = num_bytes / 1024
    for unit in ("KiB", "MiB"):
        if size < 1024:
            return f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GiB"


def _qos(connection) -> str:
    profiles = connection.ext.offered_qos_profiles
    if not profiles:
        return "none recorded"
    qos = profiles[0]
    return f"{qos.reliability.name.lower()}, {qos.durability.name.lower()}, depth {qos.depth}"


def _row(label: str, value) -> str:
    return f"{label:<{_LABEL}}{value}"


def _rows(label: str, lines: list[str]) -> list[str]:
    """``label`` before the first line, the others indented under it."""
    lines = lines or [""]
    return [_row(label, lines[0])] + [_row("", line) for line in lines[1:]]


def bag_info(path: Path) -> str:
    """The summary of the rosbag2 at ``path`` (DatasetError when it is missing or unreadable)."""
    path = Path(path)
    reader = open_bag(path)
    try:
        info = bag_metadata(path)
        files = [str(name) for name in info.get("relative_file_paths") or []]
        size = sum((path / name).stat().st_size for name in files if (path / name).is_file())
        connections = sorted(reader.connections, key=lambda c: c.topic)
        start, end = reader.start_time, max(reader.start_time, reader.end_time - 1)  # end_time: last + 1 ns
        empty = reader.message_count == 0
        lines = _rows("Files:", files)
        lines += [
            _row("Bag size:", _size(size)),
            _row("Storage id:", info.get("storage_identifier", "")),
            _row("ROS Distro:", info.get("ros_distro", "")),
            _row("Metadata version:", info.get("version", "")),
            _row("Duration:", f"{0 if empty else (end - start) / NS_PER_S:.9f}s"),
        ]
        if not empty:
            lines += [_row("Start:", _stamp(start)), _row("End:", _stamp(end))]
        lines.append(_row("Messages:", reader.message_count))
        lines += _rows("Topic information:", [
            f"Topic: {c.topic} | Type: {c.msgtype} | Count: {c.msgcount} | "
            f"Serialization Format: {c.ext.serialization_format} | QoS: {_qos(c)}"
            for c in connections
        ])
        custom = info.get("custom_data") or {}
        lines += _rows("Custom data:", [f"{key}: {custom[key]}" for key in sorted(custom)])
    finally:
        reader.close()
    return "\n".join(lines)
