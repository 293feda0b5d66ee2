"""bpy-free scene coordinate regression: encoder, head, buffer, loss, PoI filter, training, localisation, evaluation."""
