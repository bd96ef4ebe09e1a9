"""Containers (EXR, DDS), the manifest and its schema, and header-only file information."""
