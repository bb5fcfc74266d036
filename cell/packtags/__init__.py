"""PackTags (OPC 30050 / ISA-TR88.00.02) of the running cell: one snapshot, served over OPC UA and Modbus TCP
and shown by the web HMI."""
