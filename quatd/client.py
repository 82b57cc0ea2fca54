"""``quatd.client``: the control loop's side of the UDP sink (``quatd.wire.client``).

Kept at this name because users' scripts import ``quatd.client.Subscriber``.
"""

from quatd.wire.client import Subscriber

__all__ = ["Subscriber"]
