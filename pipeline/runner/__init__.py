"""bpy-free entry points: the command line, a background job's process, batch and ablation (local and Ray
engines), comparison, benchmark."""
