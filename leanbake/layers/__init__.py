"""Layered bump maps: mixture (cross-moment) textures, combined bakes and the layer bakes."""
