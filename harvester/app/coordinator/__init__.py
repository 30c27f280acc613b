"""Several arms on one plant row, one coordinator (issue #20, part 3).

Each arm's controller asks the coordinator for its next target (``detect`` hands its
candidates to :class:`~harvester.app.coordinator.client.ArmClient`); the coordinator
(:class:`~harvester.app.coordinator.service.Coordinator`) shares the section's detections,
assigns targets so that the arms' working intervals along the row keep a clearance, and
hands a target to the other arm when one aborts on it. The rules are pure functions
(:mod:`~harvester.app.coordinator.core`); the messages are JSON objects carried by a
transport (:mod:`~harvester.app.coordinator.transport`: in the same process, or over a
Zenoh session).
"""
