"""PackTags (OPC 30050 / ISA-TR88.00.02) of the running cell served over OPC UA and Modbus TCP: the servers and
the register map; the snapshot they serve and the hub they command through are cell.ports."""
