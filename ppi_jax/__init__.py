"""ppi-jax: the PPI bimanual diffusion policy as pure JAX."""
