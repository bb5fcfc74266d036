"""The cell's decisions without I/O: plain synchronous code that a runner feeds with device results."""
