"""Built-in setups (TOML), listed by ``periscope presets``."""
