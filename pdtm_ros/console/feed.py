"""Where a live view (the browser console, the Foxglove bridge) takes its servo samples from.

With a recorder in the rig (``record: true``, every `pdtm rig`): from the recorder's decimated copies,
``interfaces.live_topic(topic)`` (``/pdtm/live/...``, every ``live_decimation``-th tick, best effort;
nodes/recorder.py), so the live view adds no reader to any servo topic and costs the servo loop nothing
but the recorder's republishing (one publish per shown sample, 1/8 of one stream's samples per topic at 1024 Hz).
Without one: from the servo topics themselves, with best-effort readers, every tick; each such reader
costs every servo writer one more delivery per sample (bench/bench_dds.py), which :meth:`note` says.
Both kinds are :class:`~pdtm_ros.ros.publishing.PolledReader` s taken in batches.
"""
from __future__ import annotations

from pdtm_ros.interfaces import live_fed_topics, live_topic


class ServoFeed:
    """Polled readers of the servo topics ``topics`` (name -> message class) for a live view on ``node``."""

    def __init__(self, node, cfg, topics: dict):
        from pdtm_ros.ros.publishing import PolledReader
        from pdtm_ros.ros.qos import LIVE_DIRECT_QOS, LIVE_QOS

        fed = set(live_fed_topics(cfg))
        self.direct = [t for t in topics if t not in fed]
        self.readers = {t: PolledReader(node, cls, live_topic(t), LIVE_QOS) if t in fed
                        else PolledReader(node, cls, t, LIVE_DIRECT_QOS) for t, cls in topics.items()}

    def take(self, topic: str) -> list[tuple[bytes, dict]]:
        """What waits for servo topic ``topic``: (CDR bytes, info), oldest first."""
        return self.readers[topic].take_all()

    def note(self) -> str:
        """How this feed costs the servo loop, for the log and the page."""
        fed = [t for t in self.readers if t not in self.direct]
        parts = []
        if fed:
            parts.append(f"{', '.join(fed)} from the recorder's decimated copies ({', '.join(map(live_topic, fed))}): "
                         "no reader on a servo topic")
        if self.direct:
            parts.append(f"{', '.join(self.direct)} read directly (best effort, every tick; the rig's recorder "
                         "does not republish them: record is false or recorder.topics leaves them out): each "
                         "such reader costs the servo loop one more delivery per sample")
        return "; ".join(parts)

    def announce(self, who: str) -> None:
        """Say on stdout (the view's log) where its servo samples come from; a WARNING when a servo topic is
        read directly."""
        print(f"{who}: live servo samples: {self.note()}" if not self.direct else f"{who}: WARNING: {self.note()}",
              flush=True)

    def destroy(self) -> None:
        for r in self.readers.values():
            r.destroy()
