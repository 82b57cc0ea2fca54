"""The ``udp`` source and sink: msgpack block datagrams over UDP or Unix sockets (see
``README.md``; the schema is ``quatd.wire.schema``)."""
