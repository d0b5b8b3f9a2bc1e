"""hoi: the core of the suite: bodies, objects, anchors, offsets, latent space, geometry, metrics, readers.

``hoi`` needs only torch, numpy, scipy, trimesh, roma and the body-model packages. It never imports
``render`` or ``train``.
"""

__version__ = "0.1.0"
