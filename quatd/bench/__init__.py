"""The bench: ``quatd bench hil`` (loopback hardware-in-the-loop against a bare relay, every
transport through its peer in ``quatd.drivers``) and ``quatd demo``."""
