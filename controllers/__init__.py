"""Bundled controller files (TOML): installed as the package flexarm.data.controllers."""
