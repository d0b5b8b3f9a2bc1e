"""Training data: the kind:PATH sources, the network crop and its camera, the mixed training batch."""
