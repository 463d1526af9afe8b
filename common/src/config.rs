//! The one configuration type, loaded once (TOML, SI units), and the presets.
