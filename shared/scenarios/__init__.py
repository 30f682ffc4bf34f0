"""The paper's experiments as scenario files (TOML), loadable by name."""
