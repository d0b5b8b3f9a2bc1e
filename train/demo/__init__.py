"""``invoke demo``: the main job end to end on the embedded world, as named stages."""
