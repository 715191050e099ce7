"""Capture files: the dataset's CSV (``csv``), MCAP, BVH motion files, and the recorder."""
