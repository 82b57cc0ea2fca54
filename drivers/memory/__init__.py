"""The ``memory`` sink: blocks kept in memory (see ``README.md``)."""
