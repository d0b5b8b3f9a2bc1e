"""Fitting: the latent space (invoke pca), the losses, and the training loop with its collaborators."""
