"""render: renderers, free-viewport augmentation and the differentiable silhouette.

Importing ``render`` (or ``render.exr``, ``render.cameras``, ``render.raster``, ...) needs neither Mitsuba
nor libLLVM: Dr.Jit is configured in :mod:`render.mitsuba_util` where the Mitsuba variant is chosen, on
first use of the path tracer or the silhouette.
"""
