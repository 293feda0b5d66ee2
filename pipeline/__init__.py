"""PoI pipeline: everything a job needs, importable without Blender's UI.

Packages, bottom to top; each imports only those below it (tests/test_layout.py holds the order):
``core`` (camera maths, config schema, atomic writes), ``io`` (COLMAP, EXR, datasets), ``workspace``
(the workspace folder and the background-job protocol), ``gaussians``, ``views`` (novel views,
refiners), ``scr`` (scene coordinate regression, localisation), ``stages`` (the pipeline's steps),
``blender`` (the only bpy code, imported lazily: the Blender adapters), ``runner`` (entry points:
command line, job process, batch, ablation, Ray).
Inside the package only relative imports are used, so it works both as the top-level package
``pipeline`` (headless jobs, tests) and inside the installed extension.
"""

__version__ = "0.1.0"
SOFTWARE_NAME = "PoI Pixels of Interest"
