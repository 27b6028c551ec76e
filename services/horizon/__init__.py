"""The horizon process: robust pose estimation on the data horizon (§V, §VI-B)."""
