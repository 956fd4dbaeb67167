"""Generative models over policy parameters: the policy VAE (:mod:`.vae`) and, later, the latent diffusion model.

Importing this package loads nothing heavy; import the sub-packages you need.
"""
