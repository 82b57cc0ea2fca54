"""``quatd.client``: the control loop's side of the UDP sink (``quatd.wire.client``).

    from quatd.client import Subscriber     # in a script
    python -m quatd.client 127.0.0.1:9100   # from a shell: a line a second
"""

from quatd.wire.client import Subscriber, main

__all__ = ["Subscriber", "main"]

if __name__ == "__main__":
    raise SystemExit(main())
