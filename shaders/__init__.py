"""GLSL programs of the preview (one file per program), shipped as package data."""
