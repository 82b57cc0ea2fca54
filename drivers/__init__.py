"""The transports shipped with quatd, installed as ``quatd.drivers``: one folder each, with
its configuration model, source and sink, the bench's peer and relay, a ``README.md`` with
every key and a ``sample.toml``."""
