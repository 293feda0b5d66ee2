"""Config presets of the commands (layered over the defaults, under a config file and --set)."""

# The demo command's own settings over the defaults (the demo room is small: SCR has time for a
# longer schedule than on a real scene, and needs it: measured 87 cm at 1500, 31 cm at 5000).
DEMO = {"scene": {"source": "demo"}, "scr": {"iterations": 5000}}
# Reduced sizes for CI and quick looks (--small).
SMALL_DEMO = {
    "demo": {"n_mapping": 16, "n_query": 4, "width": 96, "height": 72, "sparse_points": 2000},
    "gaussians": {"iterations": 300, "max_side": 96},
    "novel": {"count": 8},
    "scr": {"iterations": 300, "head_width": 128, "buffer": {"samples_per_image": 512}},
}
