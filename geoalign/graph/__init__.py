"""The self-consistent factor graph of every drive (next issue)."""
