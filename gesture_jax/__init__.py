"""gesture-jax."""
