"""When each alarm the runner showed became active, was acknowledged and cleared, and the last ones of them
(PackTags ``Admin.AlarmHistory[]`` and the ``DateTime`` / ``AckDateTime`` of ``Admin.Alarm[]``).

The runner keeps only its active alarms; :class:`AlarmHistory` is told them on every change the hub hears
of (the runner announces each raised alarm before it can clear it) and remembers the times it saw.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Iterable

from cell.ports.snapshot import AlarmTag

HISTORY_SIZE = 16  # Admin.AlarmHistoryExtent: the last alarms kept, newest first


class AlarmHistory:
    def __init__(self, size: int = HISTORY_SIZE) -> None:
        self.size = size
        self._records: OrderedDict[int, AlarmTag] = OrderedDict()  # alarm id -> tag with its times

    def observe(self, active: Iterable[AlarmTag], now_s: float) -> tuple[AlarmTag, ...]:
        """Record the alarms active at wall time ``now_s``; returns them with their raised / ack times."""
        seen: list[AlarmTag] = []
        for tag in active:
            old = self._records.get(tag.alarm_id)
            raised = old.raised_t_s if old is not None else now_s
            acked = old.acked_t_s if old is not None and old.acked_t_s is not None else None
            if acked is None and tag.acknowledged_by is not None:
                acked = now_s
            rec = dataclasses.replace(tag, raised_t_s=raised, acked_t_s=acked, active=True)
            self._records[tag.alarm_id] = rec
            seen.append(rec)
        ids = {t.alarm_id for t in seen}
        for alarm_id, rec in list(self._records.items()):
            if alarm_id not in ids and rec.active:
                self._records[alarm_id] = dataclasses.replace(rec, active=False)
        while len(self._records) > self.size:
            self._records.popitem(last=False)
        return tuple(seen)

    @property
    def recent(self) -> tuple[AlarmTag, ...]:
        """The last alarms seen, newest first (``active`` false once cleared)."""
        return tuple(reversed(self._records.values()))
