"""hoi: the core of the suite: bodies, objects, anchors, offsets, latent space, geometry, metrics, readers.

``hoi`` needs only torch, numpy, scipy, trimesh, roma, pyyaml, the body-model packages and invoke (for
:mod:`hoi.cli`, the command-line style of the tasks and entry points). It never imports ``render`` or
``train``.
"""

__version__ = "0.1.0"
