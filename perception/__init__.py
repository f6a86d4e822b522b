"""The detector node: camera frames in, 15-joint observations out."""
