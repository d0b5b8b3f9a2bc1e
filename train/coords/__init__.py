"""The object-coordinate network: EPro-PnP-style 2D–3D correspondences learnt from the suite's renders."""
