"""bpy-free readers and writers: COLMAP models, layered EXRs, datasets."""
