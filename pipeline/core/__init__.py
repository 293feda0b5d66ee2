"""bpy-free foundations: errors, camera maths, the capture data model, the config schema, the demo
room's capture description."""
