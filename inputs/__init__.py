"""The bottom floor: reading the user's files (YAML, CSV) within limits, writing outputs safely, and the names
the user gives that become file names (a lot id); imports nothing from the rest of the project, so cell/,
sim_adapters/ and vision/ all read their inputs through it."""
