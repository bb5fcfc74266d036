"""The fault matrix: ``matrix`` decides the rows and judges them (pure), ``inproc`` runs them on the
in-process simulated cell, ``wire`` over the real adapters against the wire simulators."""
