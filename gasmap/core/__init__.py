"""Pure math (no file I/O): rigid/similarity transforms, alignment, camera models."""
