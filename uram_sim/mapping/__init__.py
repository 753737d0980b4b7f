"""What the drone knows: the height map and occupancy it fused from its own depth frames."""
