"""The ``modbus`` source and sink: TCP or RTU, client or server, ring or latest-value maps.

Every key, the register layouts and what is counted: ``README.md`` beside this file.
"""
