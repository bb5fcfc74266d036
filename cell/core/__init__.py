"""The deciding core of the cell: plain synchronous objects and tables, no I/O and no asyncio.

The runner (``cell.runner``) performs what the core decides through the device protocols and feeds the
results back; the store (``cell.trace``) persists what the core must remember across restarts.
"""
