"""Bundled robot model files (TOML): installed as the package flexarm.data.models."""
