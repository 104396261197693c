"""The params file: its schema and validation (config) and the core objects built from it (assembly)."""
