"""The benchmarks, one leaf module each (``adapters``, ``cell``, ``lot``, ``trace``, ``vision``; ``model``, the
deployed orientation model, is part of ``vision``), called only by ``cell.cli.bench``; each prints numbers, none
is a timed test."""
