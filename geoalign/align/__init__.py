"""Vehicle-to-map and map-to-vehicle alignment (later issues)."""
