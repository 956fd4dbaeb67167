"""Generative models over policy parameters: the policy VAE (:mod:`.vae`) and the latent diffusion model
(:mod:`.ldm`).

Importing this package loads nothing heavy; import the sub-packages you need.
"""
