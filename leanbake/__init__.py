"""leanbake: bake LEAN-mapping slope-moment textures from height and normal maps."""

__version__ = "0.1.0"
