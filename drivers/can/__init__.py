"""The ``can`` source and sink: DBC-defined frames over python-can (see ``README.md``)."""
