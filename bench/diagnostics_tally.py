"""What a node under benchmark said about itself on /diagnostics while it was measured."""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray

from hero_slam_ros.diagnostics import LEVEL_NAMES, OK, level_of


class DiagnosticsTally:
    """Counts the statuses per name and level, and the problem messages (numbers as #), of the
    arrays that arrive while ``measuring()`` is true."""

    def __init__(self, node, measuring: Callable[[], bool]):
        self.levels: dict[str, Counter] = defaultdict(Counter)
        self.problems: dict[str, Counter] = defaultdict(Counter)
        self._measuring = measuring
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_array, 50)

    def _on_array(self, msg: DiagnosticArray) -> None:
        if not self._measuring():
            return
        for status in msg.status:
            level = LEVEL_NAMES[level_of(status)]
            self.levels[status.name][level] += 1
            if level_of(status) != OK:
                self.problems[status.name][f"{level} {re.sub(r'[0-9]+([.][0-9]+)?', '#', status.message)}"] += 1

    def report(self) -> list[str]:
        lines = []
        for name, levels in sorted(self.levels.items()):
            counts = ", ".join(f"{level} {levels[level]}" for level in LEVEL_NAMES[:3])
            lines.append(f"/diagnostics '{name}': {sum(levels.values())} statuses, {counts}")
            lines += [f"    {n} x {text}" for text, n in self.problems[name].most_common(3)]
        return lines or ["/diagnostics: nothing received"]
