"""The nerfstudio plugin: semantic-splatfacto's config, model, field and datamanager."""
