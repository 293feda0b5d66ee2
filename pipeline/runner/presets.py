"""Config presets of the commands (layered over the defaults, under a config file and --set)."""

# The demo command's settings over the defaults: a sparse capture (24 mapping views, queries off the
# path) where novel views matter, sized to run on a 2-core CPU. Why each value: docs/results.md,
# "The demo room".
DEMO = {"scene": {"source": "demo"}, "demo": {"n_mapping": 24, "n_query": 16, "query_offset": 0.12},
        "gaussians": {"iterations": 500, "max_gaussians": 10000, "depth_weight": 1.0},
        "novel": {"count": 96},
        "render": {"refiner": "warp"},
        "scr": {"iterations": 6000, "depth_weight": 1.0, "hold_novel_until_gate": True, "w_min": 1.0,
                "buffer": {"image_height": 480}}}
# Reduced sizes for CI and quick looks (--small): they exercise every stage, not the accuracy
# (docs/results.md). They override every key DEMO sets, so a config file of SMALL_DEMO alone is
# `demo --small`.
SMALL_DEMO = {
    "demo": {"n_mapping": 16, "n_query": 4, "query_offset": 0.12, "width": 96, "height": 72, "sparse_points": 2000},
    "gaussians": {"iterations": 300, "max_side": 96, "max_gaussians": 10000, "depth_weight": 1.0},
    "novel": {"count": 8},
    "render": {"refiner": "warp"},
    "scr": {"iterations": 300, "head_width": 128, "buffer": {"samples_per_image": 512, "image_height": 72},
            "depth_weight": 1.0,
            "hold_novel_until_gate": True, "w_min": 1.0},
}
# The SCR modes the demo trains and evaluates beside the default mode, on the same capture and
# novel views (compare/<mode>/); the report puts them side by side.
DEMO_COMPARE = ("base",)
