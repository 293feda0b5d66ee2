"""Config presets of the commands (layered over the defaults, under a config file and --set)."""

# The demo command's own settings over the defaults. The photo-textured room converges faster than
# the former procedural one (mapping median 2.5 px after 3000 iterations, base mode), and the demo
# trains SCR twice (the default mode and base beside it): 3000 iterations each (6000: poi 6.62
# against 6.43 cm on seed 0, no better). With the warp the Gaussian model gives the novel views'
# geometry only: 500 iterations, a 10k cap and the room's exact depth as its depth loss cost 44 s
# idle (435 s loaded, where 1500 / 20k without depth took 1789 s), for poi 6.43 cm / 2.22 deg, 75 % within
# 10 cm / 5 deg, against 5.13 cm / 2.43 deg, 62.5 % (seed 0, 8 queries; base 6.52 cm either way).
# Measured on seed 0 (docs/results.md, "The demo room"): the room's exact depth as SCR's 3D term
# (scr.depth_weight; without it the heads' points lay 0.2-3.6 m too far along their rays), 96 novel
# views refined by the warp (the photos' pixels where the exact reference depth agrees) and PoI
# judging them before they train (hold_novel_until_gate): poi 5.13 cm against base 6.52 cm; with 24
# raw novel views and RGB only it was poi 9.68 against base 8.67 cm.
# Since 2026-12-16: SCR at a 480-px working height (the 240-px images upsampled: 4x the feature
# cells) with 6000 iterations, and the east/west walls' gravel and cobblestones replaced
# (demo_room.PHOTO_CROPS): seed 0 poi 3.04 cm / 1.43 deg, 87.5 % within 10 cm / 5 deg, base
# 3.24 cm (fresh clone); either change alone left the median at 5.4-7.2 cm (docs/results.md).
# Since 2026-12-17: a sparse capture, the setting where novel views matter: 24 mapping views
# instead of 96 and 16 queries instead of 8 (a median of 8 moved by a centimetre with float
# rounding alone), 12 cm off the mapping path (demo.query_offset). With 96 or 48 mapping views
# base localised the off-path queries as well as poi (2.37 / 2.62 cm against 2.30 / 2.65, seed 0);
# with 24, seed 0: poi 3.15 cm against base 3.83 cm (docs/results.md, "The demo room").
# Since 2026-12-18: scr.w_min = 1. Held until the gate (~56 % of the run), the kept novel pixels
# entered with the default decay half spent (0.44 -> 0.01). At full weight, five float32 seeds on
# the EPYC: poi 3.01 +- 0.30 cm against 3.22 +- 0.60 with the decay, base 3.33 +- 0.43 cm;
# poi - base +0.05, +0.02, -0.69, -0.85, -0.11 cm (p = 0.17) where the decay gave +0.81 and +0.43 on
# two seeds (benchmarks/results/demo_sparse_wmin1_epyc_float32.json). Measured on this preset only:
# the pipeline's default stays the paper's 0.01.
DEMO = {"scene": {"source": "demo"}, "demo": {"n_mapping": 24, "n_query": 16, "query_offset": 0.12},
        "gaussians": {"iterations": 500, "max_gaussians": 10000, "depth_weight": 1.0},
        "novel": {"count": 96},
        "render": {"refiner": "warp"},
        "scr": {"iterations": 6000, "depth_weight": 1.0, "hold_novel_until_gate": True, "w_min": 1.0,
                "buffer": {"image_height": 480}}}
# Reduced sizes for CI and quick looks (--small): they exercise every stage, not the accuracy (at
# 96 x 72 SCR has 12 x 9 feature cells per image: the queries are metres off; 160 x 120 with 24
# mapping views and 1000 SCR iterations, ten times the CI time, was still 1.7 m off). They override
# every key DEMO sets, so a config file of SMALL_DEMO alone is `demo --small`.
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
