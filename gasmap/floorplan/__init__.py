"""floorplan."""
