"""The simulated cell: ``wire_cell`` (the digital twin served with one device simulator per device, speaking the
real bytes) and ``operator`` (what a person at a simulated cell would do)."""
