"""bpy-free novel views: pose sampling, Fisher next-best-view, refiners."""
