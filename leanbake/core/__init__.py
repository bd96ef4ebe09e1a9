"""The core of a bake: slope and moment maths, input reading, encodings, precision, the bake pipeline."""
