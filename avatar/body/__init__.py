"""The body model (Anny, as a differentiable torch module) and the skeleton and skinning
records built on it."""
