"""bpy-free 3D Gaussian Splatting: the model and its PLY file, renderers (CPU, gsplat), trainer, exposure."""
