"""The one Zenoh peer configuration every part of the application opens (the ROS 2
bridge, the arms' coordinator): listen and connect endpoints only, multicast and gossip
scouting off, so a session finds no peer it was not told of."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any


def peer_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> Any:
    """A ``zenoh.Config`` for a peer listening on ``listen`` and connecting to ``connect``
    (endpoints such as ``tcp/127.0.0.1:7447``), scouting off. Needs ``eclipse-zenoh``
    (the optional extra ``ros``)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf
