"""lpwm: Latent Particle World Models (Daniel et al., ICLR 2026) as a library."""
__version__ = "0.1.0"
